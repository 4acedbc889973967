"""The 3D walker: the frontal layer's reflexes, the 3D world's walker sensors, capsule feet, the
fall criterion, and the tuner's frontal continuation stages."""

import json
import math
import os

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mpipjax.sim import demos
from mpipjax.sim import engines as E
from mpipjax.sim import model as M
from mpipjax.sim import step as St
from mpipjax.sim import walker as W
from mpipjax.sim import walker_frontal as WF
from mpipjax.sim import world as Wd
from mpipjax.tune import cmaes
from mpipjax.tune import stages as TS
from mpipjax.tune.config import TuneConfig, parse_stage


@pytest.fixture(scope="module")
def world3d():
  return Wd.make_world(TS.frontal_world(TuneConfig()))


def _phases(stance, swing, st_sw0=(0.0, 0.0), load=(0.0, 0.0), load_contra=(0.0, 0.0)):
  f = lambda x: jnp.asarray(x, jnp.float32)
  return W.Phases(f(stance), f(swing), f(st_sw0), f(load), f(load_contra))


def test_frontal_reflexes_by_hand():
  m = np.ones((2, WF.N_FRONTAL))
  m[:, WF.FRONTAL_NAMES.index("theta_f_tgt")] = 0.0  # an upright lean target
  g = {n: WF.frontal_gains(m, np)[0, i] for i, n in enumerate(WF.FRONTAL_NAMES)}
  zero = WF.FrontalSensors(0.0, 0.0, 0.0, jnp.zeros(2))
  # right leg in stance at full load, the trunk leaning 0.03 rad away from it (toward the left)
  # and falling that way at 0.1 rad/s: its abductor fires (P and D), its adductor rests
  lean = zero._replace(trunk_roll=jnp.float32(-0.03), trunk_roll_vel=jnp.float32(-0.1))
  exc = np.asarray(WF.excitation(m, lean, _phases((1, 0), (0, 1), load=(1.0, 0.0))))
  want_hab = W.BASE_STIM + g["3_HAB_PG"] * 0.03 + g["3_HAB_DG"] * 0.1
  assert 0.3 < want_hab < 1.0 and exc[0, 0] == pytest.approx(want_hab, rel=1e-5)
  assert exc[0, 1] == pytest.approx(W.BASE_STIM)
  # leaning toward the stance leg instead: its adductor fires, at half the load half as much
  toward = np.asarray(
    WF.excitation(
      m, zero._replace(trunk_roll=jnp.float32(0.05)), _phases((1, 0), (0, 1), load=(0.5, 0))
    )
  )
  assert toward[0, 1] == pytest.approx(W.BASE_STIM + 0.5 * g["3_HAD_PG"] * 0.05, rel=1e-5)
  assert toward[0, 0] == pytest.approx(W.BASE_STIM)
  lean = zero._replace(trunk_roll=jnp.float32(-0.03))
  exc = np.asarray(WF.excitation(m, lean, _phases((1, 0), (0, 1), load=(1.0, 0.0))))
  # the left (swing) leg: alpha_f = 90 deg, target c0_f - theta_f (its lean is +0.03 toward it)
  target = g["c0_f"] - 0.03
  alpha = 0.5 * math.pi
  want_l = W.BASE_STIM + g["6_HAB_PG"] * max(alpha - target, 0.0)
  assert exc[1, 0] == pytest.approx(min(want_l, 1.0), rel=1e-5)
  assert exc[1, 1] == pytest.approx(W.BASE_STIM + g["6_HAD_PG"] * max(target - alpha, 0.0))
  # moving toward the right places the right swing leg wider (abducted: its adductor fires
  # less, its abductor more than standing still)
  still = np.asarray(WF.excitation(m, zero, _phases((0, 1), (1, 0))))
  moving = np.asarray(WF.excitation(m, zero._replace(pelvis_vright=0.3), _phases((0, 1), (1, 0))))
  assert moving[0, 0] >= still[0, 0] and moving[0, 1] <= still[0, 1]
  assert moving[0, 0] - moving[0, 1] > still[0, 0] - still[0, 1]
  # every excitation within [BASE_STIM, 1]
  big = zero._replace(trunk_roll=jnp.float32(3.0), hip_adduction=jnp.asarray([-3.0, 3.0]))
  e = np.asarray(WF.excitation(3 * m, big, _phases((1, 1), (1, 1), (1, 1), (5, 5), (5, 5))))
  assert e.shape == (2, 2) and e.min() >= W.BASE_STIM and e.max() <= 1.0


def test_3d_walker_sensors_pelvis_attitude_and_hip_adduction(world3d):
  tm = world3d
  m, idx = tm.model, tm.sensors
  cfg = tm.model_config
  q, _ = M.initial_state(m, cfg, joints={"root_pitch": -0.2})  # trunk 0.2 rad forward
  d = mujoco.MjData(m)
  d.qpos[:] = q
  # a roll toward the right of 0.1 rad on top (rotation about world +x), and both hips adducted
  a = m.jnt_qposadr[0] + 3
  turn = np.zeros(4)
  mujoco.mju_axisAngle2Quat(turn, np.array([1.0, 0.0, 0.0]), 0.1)
  mujoco.mju_mulQuat(d.qpos[a : a + 4], turn, q[a : a + 4].copy())
  d.qpos[m.jnt_qposadr[m.joint("hip_adduction_r").id]] = 0.05
  d.qpos[m.jnt_qposadr[m.joint("hip_adduction_l").id]] = -0.05
  d.qvel[m.jnt_dofadr[0] : m.jnt_dofadr[0] + 3] = [1.2, -0.3, 0.0]  # forward, toward the right
  mujoco.mj_forward(m, d)
  ws = Wd.walker_sensors(d.sensordata, idx, np)
  fs = Wd.frontal_sensors(d.sensordata, idx, np)
  up = d.xmat[m.body("pelvis").id].reshape(3, 3)[:, 1]
  assert up[0] > 0 and up[1] < 0  # leaning forward and to the right
  assert 0.19 < ws.trunk_pitch < 0.21 and 0.09 < fs.trunk_roll < 0.11
  assert ws.pelvis_x == pytest.approx(d.xpos[m.jnt_bodyid[0], 0])
  assert ws.pelvis_vx == pytest.approx(1.2, abs=0.01) and fs.pelvis_vright == pytest.approx(
    0.3, abs=0.03
  )
  np.testing.assert_allclose(fs.hip_adduction, [0.05, 0.05], atol=1e-6)  # both adducted
  # adduction moves each foot toward the midline (world +y is the model's left)
  feet = [d.xpos[m.body(b).id, 1] for b in ("pros_foot_r", "calcn_l")]
  d.qpos[m.jnt_qposadr[m.joint("hip_adduction_r").id]] = 0.0
  d.qpos[m.jnt_qposadr[m.joint("hip_adduction_l").id]] = 0.0
  mujoco.mj_forward(m, d)
  assert feet[0] > d.xpos[m.body("pros_foot_r").id, 1]
  assert feet[1] < d.xpos[m.body("calcn_l").id, 1]
  # the planar model has no pelvis frame sensors: the frontal layer refuses it
  planar = Wd.make_world(M.ModelConfig(visual_meshes=False))
  with pytest.raises(ValueError, match="3D model"):
    Wd.frontal_sensors(np.zeros(planar.model.nsensordata), planar.sensors)


def test_capsule_feet_touch_at_both_ends_and_the_touch_sensors_see_them(world3d):
  tm = world3d
  m, idx = tm.model, tm.sensors
  assert m.geom("heel_r").type == mujoco.mjtGeom.mjGEOM_CAPSULE
  assert m.geom("heel_r").size[1] == pytest.approx(0.5 * TS.FRONTAL_FOOT_WIDTH)
  d = mujoco.MjData(m)
  d.qpos[:], _ = M.initial_state(m, tm.model_config, ground_clearance=0.0)
  d.qpos[m.jnt_qposadr[0] + 2] -= 0.003  # press the feet into the floor
  mujoco.mj_forward(m, d)
  per_geom = {}
  for c in range(d.ncon):
    g = int(max(d.contact[c].geom))
    per_geom[g] = per_geom.get(g, 0) + 1
  # every capsule that touches does at both ends (the pose stands on some of them)
  assert len(per_geom) >= 2 and set(per_geom.values()) == {2}
  touch = sum(d.sensordata[a] for a in idx.heel + idx.toe)
  normal = 0.0
  f6 = np.zeros(6)
  for c in range(d.ncon):
    mujoco.mj_contactForce(m, d, c, f6)
    normal += f6[0]
  assert normal > 0 and touch == pytest.approx(normal, rel=1e-6)
  # each contact resists twist (condim 4: a capsule end is a single point, a heel pad is not)
  torsion = M.WALKING_3D["torsional_friction"]
  assert tm.model_config.torsional_friction == torsion > 0
  assert all(d.contact[c].dim == 4 for c in range(d.ncon))
  assert all(d.contact[c].friction[2] == pytest.approx(torsion) for c in range(d.ncon))
  # the planar model's contacts stay points (condim 3): its walkers were tuned on them
  planar = M.build_model(M.ModelConfig(visual_meshes=False))
  assert set(planar.geom_condim[planar.geom_contype > 0].tolist()) == {3}
  with pytest.raises(ValueError, match="torsional_friction"):
    M.ModelConfig(torsional_friction=-0.01)
  for bad in (0.5, float("nan"), "10"):
    with pytest.raises(ValueError, match=r"ModelConfig.impratio must be a number in \[1, 100\]"):
      M.ModelConfig(impratio=bad)


def test_the_planar_set_walks_the_held_3d_world_and_falls_when_tipped(world3d):
  # The frontal plane held (hip adduction springs, pelvis assist: the first frontal stage) and
  # the frontal reflexes off: the committed planar amputee set walks the 3D world.
  tm = world3d
  TS.set_frontal_spring(tm, TS.FRONTAL_SPRING)
  params, _ = W.load_params("amputee")
  frontal = np.zeros((2, WF.N_FRONTAL))
  reflex = np.concatenate([np.asarray(params.reflex), frontal], 1)
  batched = W.WalkerParams(reflex[None], np.asarray(params.init)[None])
  states = Wd.initial_states(tm, batched, None, 1)
  rc = St.RolloutConfig(duration=6.0, frontal_assist=TS.FRONTAL_ASSIST)
  res = E.MujocoEngine(tm, rc, nthread=1).run(batched, states, prosthesis=np.zeros(1))
  assert not res.fell[0] and res.distance[0] > 4.0 and res.strikes[0] >= 4
  TS.set_frontal_spring(tm, 0.0)
  # the fall criterion of the free root: a tilt beyond max_pitch, in any direction
  q, v = M.initial_state(tm.model, tm.model_config)
  a = tm.model.jnt_qposadr[0] + 3
  for axis, turned in (([1.0, 0.0, 0.0], True), ([0.0, 1.0, 0.0], True), ([0.0, 0.0, 1.0], False)):
    for angle, tipped_over in ((0.9, False), (1.1, True), (2.5, True)):
      fallen = tipped_over and turned  # turning about the vertical is never a fall
      turn, tipped = np.zeros(4), q.copy()
      mujoco.mju_axisAngle2Quat(turn, np.array(axis), angle)
      mujoco.mju_mulQuat(tipped[a : a + 4], turn, q[a : a + 4].copy())
      got = St.fell(tipped, v, np.zeros(tm.model.na), tm, St.RolloutConfig(), xp=np)
      assert bool(got) is fallen, (axis, angle)
      jgot = St.fell(
        jnp.asarray(tipped), jnp.asarray(v), jnp.zeros(tm.model.na), tm, St.RolloutConfig()
      )
      assert bool(jgot) is fallen


def test_frontal_stages_widths_and_errors(world3d):
  assert parse_stage("frontal:0.25") == ("frontal", 0.25)
  with pytest.raises(ValueError, match="frontal:<r>"):
    parse_stage("frontal:2")
  planar, _ = W.load_params("amputee")
  wide = TS.with_width(planar, W.N_REFLEX + WF.N_FRONTAL)
  assert np.asarray(wide.reflex).shape == (2, 60)
  np.testing.assert_array_equal(np.asarray(wide.reflex)[:, :51], np.asarray(planar.reflex))
  np.testing.assert_array_equal(np.asarray(wide.reflex)[:, 51:], np.tile(TS.FRONTAL_START, (2, 1)))
  x = TS.encode(wide, symmetric=False)
  back = TS.decode(x, symmetric=False, width=60)
  np.testing.assert_allclose(back.reflex, np.clip(wide.reflex, 0, 3))
  with pytest.raises(ValueError, match="3D set"):
    TS.with_width(wide, W.N_REFLEX)
  W.check_params(wide)  # a 3D set passes the walker's shape check
  with pytest.raises(ValueError, match="delays"):
    St.walker_step(world3d, W.WalkerConfig(delayed=True))
  with pytest.raises(ValueError, match="frontal_assist"):
    St.RolloutConfig(frontal_assist=-1.0)
  # the intact model's 3D stages: symmetric, the same world and hold
  assert parse_stage("frontal_intact:0.5") == ("frontal_intact", 0.5)
  assert TS.model_variant("frontal_intact:1") == "intact_3d"
  with pytest.raises(ValueError, match="frontal_intact:<r>"):
    parse_stage("frontal_intact:x")
  held = TS.make_stage("frontal_intact:0.5", TuneConfig(threads=1))
  mc = held.tm.model_config
  assert held.symmetric and held.width == 60 and mc.variant == "intact" and not mc.planar
  assert mc.torsional_friction == M.WALKING_3D["torsional_friction"]
  assert held.runner.rc.frontal_assist == pytest.approx(0.5 * TS.FRONTAL_ASSIST)
  j = held.tm.model.joint("hip_adduction_l").id
  assert held.tm.model.jnt_stiffness[j] == pytest.approx(0.5 * TS.FRONTAL_SPRING)
  assert cmaes.provenance(TuneConfig(), "frontal_intact:1", "c", {})["foot_width"] == 0.08


def test_the_bar_reports_step_width_and_the_knee_adduction_peak_in_3d(world3d):
  # The bar on the held 3D world (the planar set, frontal reflexes off): step widths from the
  # heels' positions at heel strikes and the knee adduction moment's stride peaks (%BW x height)
  from mpipjax.tune import bar

  tm = world3d
  TS.set_frontal_spring(tm, TS.FRONTAL_SPRING)
  params, _ = W.load_params("amputee")
  reflex = np.concatenate([np.asarray(params.reflex), np.zeros((2, WF.N_FRONTAL))], 1)
  res = bar.evaluate_bar(
    tm,
    W.WalkerParams(reflex, np.asarray(params.init)),
    2,
    2,
    4.0,
    None,
    0,
    2,
    0.01,
    knee_walkers=1,
    frontal_assist=TS.FRONTAL_ASSIST,
  )
  TS.set_frontal_spring(tm, 0.0)
  assert res["walked_fraction"] == 1.0
  # no falls: a zero rate whose interval's upper end is the exact 3.69 falls over the strides
  assert res["strides_walked"] >= 4 and res["fall_time_median_s"] is None
  rate, low, high = res["falls_per_100_strides"]
  assert rate == 0.0 == low and high == pytest.approx(
    100 * 3.6889 / res["strides_walked"], rel=1e-4
  )
  assert res["projected_walked_fraction"][0] == 1.0
  assert 0.02 < res["step_width_m"] < 0.4 and res["step_width_sd_m"] >= 0.0
  peaks = res["knee_adduction_peak_pct_bw_ht"]
  assert len(peaks) == 2 and all(np.isfinite(p) for p in peaks)
  planar = bar.evaluate_bar(
    Wd.make_world(M.ModelConfig(visual_meshes=False)), params, 1, 1, 2.0, None, 0, 1, 0.01, 0
  )
  assert "step_width_m" not in planar and "knee_adduction_peak_pct_bw_ht" not in planar


def _posed(tm, yaw, pitch, roll):
  """The 3D walker's start turned by ``yaw``, leaning ``pitch`` forward and ``roll`` to the
  right in its heading (roll, then pitch, about the axes of a body still facing +x; then the
  turn)."""
  m = tm.model
  q, _ = M.initial_state(m, tm.model_config)
  a = m.jnt_qposadr[0] + 3
  turn = np.zeros(4)
  for axis, angle in (([1.0, 0.0, 0.0], roll), ([0.0, 1.0, 0.0], pitch), ([0.0, 0.0, 1.0], yaw)):
    mujoco.mju_axisAngle2Quat(turn, np.asarray(axis, float), angle)
    mujoco.mju_mulQuat(q[a : a + 4], turn, q[a : a + 4].copy())
  d = mujoco.MjData(m)
  d.qpos[:] = q
  mujoco.mj_kinematics(m, d)
  return d


def test_3d_walker_sensors_read_the_heading_frame_and_their_rates_match_the_motion(world3d):
  # A walker turned 0.6 rad to the left, leaning forward and to its right in its own heading,
  # moving along its heading and to its right: the sensors read the lean and the velocities in
  # the heading frame. Its pitch and roll rates (the angular velocity about the heading frame's
  # lateral and forward axes, as a gyroscope reads them) equal the derivatives of pitch and roll
  # (finite differences) for a rotation about that axis.
  tm = world3d
  m, idx = tm.model, tm.sensors
  dof, root = m.jnt_dofadr[0], m.jnt_bodyid[0]
  yaw = 0.6
  h = np.array([math.cos(yaw), math.sin(yaw), 0.0])
  right = np.cross(h, [0.0, 0.0, 1.0])
  d = _posed(tm, yaw, 0.2, 0.1)
  d.qvel[dof : dof + 3] = 1.1 * h + 0.2 * right
  mujoco.mj_forward(m, d)
  ws = Wd.walker_sensors(d.sensordata, idx, np)
  fs = Wd.frontal_sensors(d.sensordata, idx, np)
  att = Wd.pelvis_attitude(d.sensordata[idx.pelvis_quat : idx.pelvis_quat + 4], np)
  np.testing.assert_allclose(att, (0.2, 0.1 / math.cos(0.2), yaw), atol=1e-3)
  assert ws.pelvis_vx == pytest.approx(1.1, abs=1e-6) and fs.pelvis_vright == pytest.approx(0.2)
  foot = d.sensordata[idx.foot_x[0] : idx.foot_x[0] + 3]
  assert ws.foot_x[0] == pytest.approx(foot @ h)  # the feet's forward positions: along h too
  dt = 1e-6
  for (pitch, roll), axis, which in (
    ((0.2, 0.0), np.cross([0.0, 0.0, 1.0], h), 0),
    ((0.0, 0.1), h, 1),
  ):
    d = _posed(tm, yaw, pitch, roll)
    rot = d.xmat[root].reshape(3, 3)
    d.qvel[dof + 3 : dof + 6] = rot.T @ (0.5 * axis)  # the free joint's body-frame rate
    mujoco.mj_forward(m, d)
    rate = (
      Wd.walker_sensors(d.sensordata, idx, np).trunk_pitch_vel,
      Wd.frontal_sensors(d.sensordata, idx, np).trunk_roll_vel,
    )[which]
    before = Wd.pelvis_attitude(d.sensordata[idx.pelvis_quat : idx.pelvis_quat + 4], np)[which]
    q2 = d.qpos.copy()
    mujoco.mj_integratePos(m, q2, d.qvel, dt)
    d.qpos[:] = q2
    mujoco.mj_forward(m, d)
    after = Wd.pelvis_attitude(d.sensordata[idx.pelvis_quat : idx.pelvis_quat + 4], np)[which]
    assert rate == pytest.approx(0.5, rel=1e-6)
    assert (after - before) / dt == pytest.approx(0.5, rel=1e-4)
  # a set of the wrong width for the world is refused when the step is traced
  step = St.walker_step(tm, St.walker_config(tm, St.RolloutConfig()))
  params, _ = W.load_params("amputee")
  with pytest.raises(ValueError, match="60 multipliers per leg, got 51"):
    step(
      W.WalkerParams(jnp.asarray(params.reflex), jnp.asarray(params.init)),
      None,
      jnp.zeros(m.nsensordata),
      0.0,
    )


def test_a_3d_set_records_and_rebuilds_its_world():
  # What a frontal stage saves with its walker is enough to rebuild the world it walked.
  cfg = TuneConfig(stages=("frontal:1",), impratio=1.5)  # a harder-friction continuation step
  meta = cmaes.provenance(cfg, "frontal:1", "cmd", {})
  assert meta["model"] == "amputee_3d" and meta["impratio"] == 1.5
  rebuilt, tuned = demos.model_config_for(meta), TS.frontal_world(cfg)
  keys = ("planar", "hip_rotation", "foot_width", "torsional_friction", "ankle_stiffness")
  for k in keys + ("impratio",):
    assert getattr(rebuilt, k) == getattr(tuned, k), k
  assert M.build_model(rebuilt).opt.impratio == 1.5
  # a set saved before torsion (or the impedance ratio) was recorded was tuned without it
  # (MuJoCo's default ratio, 1); planar sets stay planar
  old = {k: v for k, v in meta.items() if k not in ("torsional_friction", "impratio")}
  assert demos.model_config_for(old).torsional_friction == 0.0
  assert demos.model_config_for(old).impratio == 1.0
  assert demos.model_config_for(cmaes.provenance(cfg, "robust", "cmd", {})).planar
  # a held stage's set falls in the released world: refused
  with pytest.raises(ValueError, match="stage 'frontal:0.985' walked with its frontal plane held"):
    demos.model_config_for(cmaes.provenance(cfg, "frontal:0.985", "cmd", {}))
  # one set tiled for n walkers keeps its width (60 for 3D, 51 planar)
  p = TS.with_width(W.default_params(), W.N_REFLEX + W.N_FRONTAL_3D)
  t = W.tile_params(p, 3)
  assert t.reflex.shape == (3, 2, W.N_REFLEX + W.N_FRONTAL_3D) and t.init.shape == (3, W.N_INIT)
  np.testing.assert_array_equal(t.reflex[2], np.asarray(p.reflex))


TUNE3D = os.path.join(
  os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments", "results", "tune3d"
)


@pytest.mark.parametrize(
  "name",
  [
    "walker_frontal_1_torsion.json",
    "walker_frontal_1_torsion_15s.json",
    "walker_frontal_1_torsion_20s_sd.json",
    "walker_frontal_1_torsion_r16.json",
    "walker_frontal_1_torsion_r16_asym.json",
  ],
)
def test_the_committed_3d_set_walks_the_released_world_a_few_strides(name):
  # The tuner's 3D sets in the world they record (model.WALKING_3D: torsional friction), nothing
  # held: no hip-adduction spring, no pelvis assist; from the nominal start each walks 5 s.
  path = os.path.join(TUNE3D, name)
  with open(path) as f:
    meta = json.load(f)
  mc = demos.model_config_for(meta)
  assert mc == TS.frontal_world(TuneConfig())  # the set records the world the stages walk
  tm = Wd.make_world(mc)
  params = TS.load_start(path)
  assert np.shape(params.reflex) == (2, W.N_REFLEX + WF.N_FRONTAL)
  batched = W.tile_params(params, 1)
  states = Wd.initial_states(tm, batched, None, 1)
  res = E.MujocoEngine(tm, St.RolloutConfig(duration=5.0), nthread=1).run(
    batched, states, prosthesis=np.zeros(1)
  )
  assert not res.fell[0] and res.distance[0] > 3.0 and res.strikes[0] >= 4
