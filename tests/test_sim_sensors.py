"""Sensor channels: names, units, signs, and physics identities in a held static pose (MuJoCo)."""

import mujoco
import numpy as np
import pytest

from mpipjax.data import GROUPS
from mpipjax.sim import model as M
from mpipjax.sim import sensors as S

G = 9.81


def _hold(cfg, joints, excitation=0.0, seconds=1.2):
  """Hold a pose with joint PD torques and an upright pelvis (external pitch torque, a pure
  moment: no vertical force on any leg) until static; return model, data, sensor layout."""
  m = M.build_model(cfg)
  slay = S.sensor_layout(m, cfg)
  lay = slay.base
  d = mujoco.MjData(m)
  d.qpos[:], _ = M.initial_state(m, cfg, joints=joints)
  ref = d.qpos.copy()
  held = [
    (lay.hip_qpos, lay.hip_dof, 1500, 40),
    (lay.knee_qpos, lay.knee_dof, 1000, 20),
    (lay.ankle_qpos, lay.ankle_dof, 300, 1),
    (lay.mtp_qpos, lay.mtp_dof, 2, 0.02),
  ]
  d.ctrl[list(lay.muscle_ctrl)] = excitation
  for _ in range(int(seconds / m.opt.timestep)):
    d.qfrc_applied[:] = 0
    for qa, da, kp, kv in held:
      for s in range(2):
        if qa[s] >= 0 and not (qa is lay.ankle_qpos and s == lay.prosthesis_side):
          d.qfrc_applied[da[s]] = -kp * (d.qpos[qa[s]] - ref[qa[s]]) - kv * d.qvel[da[s]]
    d.qfrc_applied[lay.root_pitch_dof] = (
      -3000 * d.qpos[lay.root_pitch_qpos] - 300 * d.qvel[lay.root_pitch_dof]
    )
    mujoco.mj_step(m, d)
  mujoco.mj_forward(m, d)
  return m, d, slay


@pytest.fixture(scope="module")
def standing():
  cfg = M.ModelConfig()
  m, d, slay = _hold(
    cfg,
    {"knee_angle_r": -0.2, "knee_angle_l": -0.2, "hip_flexion_r": 0.1, "hip_flexion_l": 0.1},
    excitation=0.15,
  )
  return cfg, m, d, slay, dict(zip(slay.channel_names, S.read_mujoco(m, d, slay)))


def _below_knee_mass(m, body):
  ids = {body}
  for b in range(body + 1, m.nbody):
    if m.body_parentid[b] in ids:
      ids.add(b)
  return sum(m.body_mass[i] for i in ids)


def test_channel_schema(standing):
  _, m, _, slay, ch = standing
  triples = S.channels(slay)
  names = [t[0] for t in triples]
  assert tuple(names) == slay.channel_names and len(set(names)) == len(names)
  assert all(t[1] in GROUPS for t in triples)
  assert [t[0] for t in triples[: slay.n_observed]] == [t[0] for t in S.OBSERVED]
  units = dict((t[0], t[2]) for t in triples)
  assert units["heel_force_r"] == "N" and units["thigh_angle_l"] == "rad"
  assert units["thigh_velocity_r"] == "rad/s" and units["knee_moment_l"] == "N*m"
  assert (
    units["prosthesis_offset"] == "rad"
    and dict((t[0], t[1]) for t in triples)["prosthesis_offset"] == "control"
  )
  # one force channel per muscle (21 in the amputee) and 6 groups per side
  assert sum(n.startswith("force_") for n in names) == len(slay.base.muscle_ctrl) == 21
  assert sum(n.startswith("group_") for n in names) == 12
  assert S.channel_index(slay, ["pelvis_z", "heel_force_r"]).tolist() == [
    names.index("pelvis_z"),
    0,
  ]
  with pytest.raises(ValueError, match="unknown channels"):
    S.channel_index(slay, ["knee_force_r"])


def test_static_pose_knee_reaction_is_weight_above_knee(standing):
  _, m, d, slay, ch = standing
  lay = slay.base
  assert np.abs(d.qvel).max() < 0.05  # static
  weight = lay.total_mass * G
  below = [_below_knee_mass(m, lay.tibia_body[s]) for s in range(2)]
  assert ch["grf_z_r"] + ch["grf_z_l"] == pytest.approx(weight, rel=2e-3)
  assert ch["heel_force_r"] + ch["toe_force_r"] == pytest.approx(ch["grf_z_r"], rel=1e-6)
  for s, side in enumerate("rl"):
    # compressive vertical knee force = the leg's load minus the weight below the knee
    assert ch[f"knee_reaction_vertical_{side}"] == pytest.approx(
      ch[f"grf_z_{side}"] - below[s] * G, rel=3e-3
    )
    assert ch[f"knee_reaction_vertical_{side}"] > 50.0
    # nearly vertical shank: axial compression ~ vertical compression
    assert ch[f"knee_reaction_axial_{side}"] == pytest.approx(
      ch[f"knee_reaction_vertical_{side}"], rel=0.02
    )
  total = ch["knee_reaction_vertical_r"] + ch["knee_reaction_vertical_l"]
  assert total == pytest.approx(weight - sum(below) * G, rel=3e-3)  # weight above the knees


def test_knee_contact_matches_mujoco_joint_force(standing):
  """knee_contact = intersegmental - muscle pulls, computed from tendon geometry, equals MuJoCo's
  own muscle-excluding cfrc_int (C applies tendon forces on bodies); muscles add compression."""
  _, m, d, slay, ch = standing
  f = S.joint_structure_force_mujoco(m, d, slay)
  for s, side in enumerate("rl"):
    assert ch[f"knee_contact_vertical_{side}"] == pytest.approx(-f[s, 2], rel=1e-4)
    assert ch[f"knee_contact_vertical_{side}"] > ch[f"knee_reaction_vertical_{side}"] + 50.0


def test_observed_channels_signs(standing):
  cfg, m, d, slay, ch = standing
  lay = slay.base
  for s, side in enumerate("rl"):
    assert ch[f"heel_force_{side}"] > 0 and ch[f"toe_force_{side}"] >= 0
    expected = d.qpos[lay.root_pitch_qpos] + d.qpos[lay.hip_qpos[s]]
    assert ch[f"thigh_angle_{side}"] == pytest.approx(expected, abs=2e-3)  # femur axis vs hip line
    assert ch[f"thigh_angle_{side}"] == pytest.approx(0.1, abs=0.03)  # flexed: knee ahead
  assert ch["prosthesis_ankle_angle"] == pytest.approx(d.qpos[lay.ankle_qpos[0]], rel=1e-6)
  assert ch["prosthesis_offset"] == pytest.approx(0.0)
  theta, omega = d.qpos[lay.ankle_qpos[0]], d.qvel[lay.ankle_dof[0]]
  assert ch["prosthesis_torque"] == pytest.approx(-225.0 * theta - omega, rel=1e-5)
  assert ch["ankle_torque_r"] == pytest.approx(ch["prosthesis_torque"], rel=1e-5)
  assert all(ch[n] >= 0 for n in slay.channel_names if n.startswith(("force_", "group_")))
  groups = dict(zip(M.PAPER_MUSCLE_GROUPS, lay.group_ids[0]))
  assert ch["group_vasti_r"] == pytest.approx(-d.actuator_force[groups["vasti"][0]], rel=1e-5)


def test_thigh_velocity_sign():
  cfg = M.ModelConfig()
  m = M.build_model(cfg)
  slay = S.sensor_layout(m, cfg)
  d = mujoco.MjData(m)
  d.qpos[:], d.qvel[:] = M.initial_state(
    m, cfg, velocities={"hip_flexion_l": 2.0, "root_pitch": 0.5}
  )
  mujoco.mj_forward(m, d)
  ch = dict(zip(slay.channel_names, S.read_mujoco(m, d, slay)))
  assert ch["thigh_velocity_l"] == pytest.approx(2.5, rel=1e-4)
  assert ch["thigh_velocity_r"] == pytest.approx(0.5, rel=1e-4)
  assert ch["heel_force_r"] == 0.0 or ch["heel_force_r"] >= 0.0


def test_many_states_at_once_equal_one_at_a_time_and_a_per_contact_reference():
  # A drop onto the ground: states with no contact, then with a varying number (the batch pads
  # its contact slots). inputs_from_mujoco_states == inputs_from_mujoco state by state, and the
  # spheres' forces == a per-contact sum written here from MuJoCo's own contact API.
  cfg = M.ModelConfig(variant="amputee", visual_meshes=False)
  m = M.build_model(cfg)
  slay = S.sensor_layout(m, cfg)
  d = mujoco.MjData(m)
  d.qpos[:], _ = M.initial_state(m, cfg)
  d.qpos[slay.base.root_z_qpos] += 0.04
  spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
  states, ctrls = [], []
  for k in range(400):
    if k % 20 == 0:
      s = np.zeros(mujoco.mj_stateSize(m, spec))
      mujoco.mj_getState(m, d, s, spec)
      states.append(s)
      ctrls.append(np.full(m.nu, 0.05))
    d.ctrl[:] = 0.05
    mujoco.mj_step(m, d)
  states, ctrls = np.array(states), np.array(ctrls)
  batch = S.inputs_from_mujoco_states(m, mujoco.MjData(m), slay, states, ctrls)
  assert batch.qpos.shape == (20, m.nq) and batch.sphere_force.shape == (20, 4, 3)
  d = mujoco.MjData(m)
  ncons, f6 = [], np.zeros(6)
  for i in range(len(states)):
    mujoco.mj_setState(m, d, states[i], spec)
    d.ctrl[:] = ctrls[i]
    mujoco.mj_forward(m, d)
    one = S.inputs_from_mujoco(m, d, slay)
    for name, a, b in zip(S.SensorInputs._fields, one, batch):
      np.testing.assert_allclose(b[i], a, rtol=0, atol=1e-12, err_msg=name)
    ncons.append(d.ncon)
    want = np.zeros((4, 3))
    for c in range(d.ncon):
      mujoco.mj_contactForce(m, d, c, f6)
      world = d.contact[c].frame.reshape(3, 3).T @ f6[:3]  # on geom2
      for k, g in enumerate(slay.spheres):
        want[k] += world * (int(d.contact[c].geom[1] == g) - int(d.contact[c].geom[0] == g))
    np.testing.assert_allclose(batch.sphere_force[i], want, atol=1e-9)
  assert min(ncons) == 0 and len(set(ncons)) >= 3  # in the air, then landing: slots padded
  # the observed-only gather (what the host controllers read each tick): the same observed
  # channels bit for bit, the fields it skips left zero
  lean = S.inputs_from_mujoco_states(m, mujoco.MjData(m), slay, states, ctrls, observed_only=True)
  for i in range(len(states)):
    full_i = S.SensorInputs(*(a[i] for a in batch))
    lean_i = S.SensorInputs(*(a[i] for a in lean))
    np.testing.assert_array_equal(
      np.asarray(S.compute_observed(lean_i, slay)), np.asarray(S.compute_observed(full_i, slay))
    )
  for name in ("cfrc_int", "xanchor", "subtree_com", "actuator_force", "qfrc_actuator"):
    assert not getattr(lean, name).any(), name
  np.testing.assert_array_equal(lean.sphere_point, batch.sphere_point)
  gather = S._MujocoGather(m, d, slay, 1)  # the spheres' bottoms: centre minus (0, 0, radius)
  gather.read(d, 0)
  want = [d.geom_xpos[g] - np.array([0.0, 0.0, m.geom_size[g, 0]]) for g in slay.spheres]
  np.testing.assert_array_equal(gather.bottoms[0], np.stack(want))
  with pytest.raises(ValueError, match="states, ctrls"):
    S.inputs_from_mujoco_states(m, d, slay, states, ctrls[:, :3])
