"""The walker model: structure, prosthesis, contacts, MJX compatibility, configuration errors."""

import mujoco
import numpy as np
import pytest

from mpipjax.sim import model as M

ANKLE_MUSCLES = ("gastroc", "soleus", "tibant", "edl", "fdl")
KNEE_HIP_MUSCLES = (
  "abd",
  "add",
  "hamstrings",
  "bifemsh",
  "glutmax",
  "iliopsoas",
  "rectfem",
  "vasti",
)


@pytest.fixture(scope="module")
def amputee():
  cfg = M.ModelConfig()
  return cfg, M.build_model(cfg)


@pytest.fixture(scope="module")
def intact():
  cfg = M.ModelConfig(variant="intact")
  return cfg, M.build_model(cfg)


def _names(m, objtype, n):
  return {mujoco.mj_id2name(m, objtype, i) for i in range(n)}


def test_amputee_structure(amputee):
  cfg, m = amputee
  bodies = _names(m, mujoco.mjtObj.mjOBJ_BODY, m.nbody)
  joints = _names(m, mujoco.mjtObj.mjOBJ_JOINT, m.njnt)
  acts = _names(m, mujoco.mjtObj.mjOBJ_ACTUATOR, m.nu)
  assert {
    "pelvis",
    "femur_r",
    "pros_tibia_r",
    "pros_foot_r",
    "femur_l",
    "tibia_l",
    "talus_l",
    "calcn_l",
    "toes_l",
  } <= bodies
  assert not {"tibia_r", "talus_r", "calcn_r", "toes_r", "gastroc_r_med_gas_r-P2"} & bodies
  assert {
    "root_x",
    "root_z",
    "root_pitch",
    "hip_flexion_r",
    "knee_angle_r",
    "ankle_angle_r",
    "hip_flexion_l",
    "knee_angle_l",
    "ankle_angle_l",
    "mtp_angle_l",
  } <= joints
  assert not {"hip_adduction_r", "hip_rotation_l", "mtp_angle_r", "root"} & joints
  for mus in ANKLE_MUSCLES:
    assert f"{mus}_r" not in acts and f"{mus}_l" in acts
  for mus in KNEE_HIP_MUSCLES:
    assert f"{mus}_r" in acts and f"{mus}_l" in acts
  assert "prosthesis_ankle_r" in acts
  assert m.nu == 8 + 13 + 1 and m.nsensor == 0 and m.npair == 0
  assert m.body("pros_tibia_r").mass[0] == pytest.approx(1.854)
  assert m.body("pros_foot_r").mass[0] == pytest.approx(0.426)
  # no tendon of a remaining muscle touches the prosthesis
  lay = M.layout(m, cfg)
  assert lay.prosthesis_side == 0 and len(lay.muscle_ids[0]) == 8 and len(lay.muscle_ids[1]) == 13


def test_intact_structure_and_mass(intact):
  cfg, m = intact
  lay = M.layout(m, cfg)
  assert m.nu == 26 and lay.prosthesis_actuator == -1 and lay.prosthesis_side == -1
  assert lay.muscle_names[0] == tuple(n[:-1] + "r" for n in lay.muscle_names[1])
  # MyoLeg26 is 78.1 kg; the 10 via-point bodies gain 9 g each (ModelConfig.via_point_mass)
  assert lay.total_mass == pytest.approx(78.09 + 10 * 0.009, abs=0.01)


def test_prosthesis_spring_law(amputee):
  cfg, m = amputee
  lay = M.layout(m, cfg)
  a = lay.prosthesis_actuator
  np.testing.assert_allclose(m.actuator_gainprm[a, 0], cfg.ankle_stiffness)
  np.testing.assert_allclose(
    m.actuator_biasprm[a, :3], [0.0, -cfg.ankle_stiffness, -cfg.ankle_damping]
  )
  np.testing.assert_allclose(m.actuator_ctrlrange[a], cfg.offset_bounds)
  d = mujoco.MjData(m)
  d.qpos[:], d.qvel[:] = M.initial_state(m, cfg)
  theta, omega, ref = 0.13, -0.7, -0.05
  d.qpos[lay.ankle_qpos[0]], d.qvel[lay.ankle_dof[0]], d.ctrl[a] = theta, omega, ref
  mujoco.mj_forward(m, d)
  assert d.actuator_force[a] == pytest.approx(-225.0 * (theta - ref) - 1.0 * omega, rel=1e-9)
  # ctrl beyond the bounds is clamped to them (MuJoCo clamps limited ctrl)
  d.ctrl[a] = 1.0
  mujoco.mj_forward(m, d)
  assert d.actuator_force[a] == pytest.approx(-225.0 * (theta - 0.2) - omega, rel=1e-9)


def test_only_spheres_collide_with_zero_margins(amputee, intact):
  for cfg, m in (amputee, intact):
    lay = M.layout(m, cfg)
    spheres = set(lay.heel_geom + lay.toe_geom)
    floor = m.geom("floor").id
    for g in range(m.ngeom):
      collides = m.geom_contype[g] or m.geom_conaffinity[g]
      assert bool(collides) == (g in spheres or g == floor), m.geom(g).name
      assert m.geom_margin[g] == 0.0 and m.geom_gap[g] == 0.0
    for g in spheres:
      assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
      assert m.geom_size[g, 0] == cfg.contact_radius
    # spheres do not collide with one another
    g1, g2 = lay.heel_geom[0], lay.toe_geom[1]
    assert not (
      m.geom_contype[g1] & m.geom_conaffinity[g2] or m.geom_contype[g2] & m.geom_conaffinity[g1]
    )


def test_mjx_put_model_and_contact_count(amputee):
  from mujoco import mjx

  cfg, m = amputee
  mx = mjx.put_model(m, impl="jax")
  d = mjx.make_data(mx, impl="jax")
  assert d._impl.contact.geom.shape[0] == 4  # one contact slot per sphere, nothing else
  assert mx.nv == m.nv


def test_initial_state_feet_on_floor_and_overrides(amputee):
  cfg, m = amputee
  lay = M.layout(m, cfg)
  q, v = M.initial_state(
    m, cfg, joints={"knee_angle_l": -0.4, "hip_flexion_l": 0.3}, forward_speed=1.1
  )
  d = mujoco.MjData(m)
  d.qpos[:] = q
  mujoco.mj_kinematics(m, d)
  bottoms = [d.geom_xpos[g][2] - m.geom_size[g, 0] for g in lay.heel_geom + lay.toe_geom]
  assert min(bottoms) == pytest.approx(0.0, abs=1e-9)
  assert q[lay.knee_qpos[1]] == -0.4 and q[lay.hip_qpos[1]] == 0.3
  assert v[lay.root_x_dof] == 1.1
  # root_z is the pelvis height, root_x its forward position
  assert d.xpos[lay.pelvis_body][2] == pytest.approx(q[lay.root_z_qpos])
  assert d.xpos[lay.pelvis_body][0] == pytest.approx(q[lay.root_x_qpos])
  # the knee's coupled translation follows the knee angle
  e = next(i for i in range(m.neq) if m.joint(m.eq_obj1id[i]).name == "knee_l_translation2")
  c = m.eq_data[e, :5]
  x = -0.4
  adr = m.jnt_qposadr[m.eq_obj1id[e]]
  assert q[adr] == pytest.approx(c[1] * x + c[2] * x**2 + c[3] * x**3 + c[4] * x**4)
  with pytest.raises(ValueError, match="unknown joint 'knee_r'"):
    M.initial_state(m, cfg, joints={"knee_r": 0.1})
  with pytest.raises(ValueError, match="must be finite"):
    M.initial_state(m, cfg, joints={"knee_angle_r": np.nan})


def test_sagittal_sign_conventions(amputee):
  """Forward is +x; hip flexion swings the foot forward; knee flexion (negative) moves the
  ankle backward; positive pitch leans the torso back."""
  cfg, m = amputee
  lay = M.layout(m, cfg)
  d = mujoco.MjData(m)

  def at(**joints):
    d.qpos[:], _ = M.initial_state(m, cfg, joints=joints)
    mujoco.mj_kinematics(m, d)
    return d.xanchor[lay.ankle_jnt[1]].copy(), d.xpos[m.body("head").id].copy()

  ankle0, torso0 = at()
  assert at(hip_flexion_l=0.3)[0][0] > ankle0[0] + 0.1
  assert at(knee_angle_l=-0.5)[0][0] < ankle0[0] - 0.1
  assert at(root_pitch=0.2)[1][0] < torso0[0] - 0.1
  assert lay.heel_geom[0] != lay.toe_geom[0]
  d.qpos[:], _ = M.initial_state(m, cfg)
  mujoco.mj_kinematics(m, d)
  assert d.geom_xpos[lay.toe_geom[0]][0] > d.geom_xpos[lay.heel_geom[0]][0] + 0.1


def test_3d_and_left_prosthesis_variants():
  cfg = M.ModelConfig(planar=False, prosthesis_side="l")
  m = M.build_model(cfg)
  lay = M.layout(m, cfg)
  assert m.joint("root").type == mujoco.mjtJoint.mjJNT_FREE
  assert m.joint("hip_adduction_r").id >= 0 and lay.root_pitch_qpos == -1
  assert lay.prosthesis_side == 1 and m.body("pros_foot_l").id >= 0 and m.body("calcn_r").id >= 0


def test_save_xml_reloads(tmp_path, amputee):
  cfg, m = amputee
  path = tmp_path / "walker.xml"
  M.save_xml(cfg, str(path))
  m2 = mujoco.MjModel.from_xml_path(str(path))
  assert (m2.nq, m2.nv, m2.nu) == (m.nq, m.nv, m.nu)
  assert np.sum(m2.body_mass) == pytest.approx(np.sum(m.body_mass))


@pytest.mark.parametrize(
  "kwargs, match",
  [
    (dict(variant="transfemoral"), "variant must be one of"),
    (dict(prosthesis_side="right"), "prosthesis_side must be one of"),
    (dict(timestep=0.0), "timestep"),
    (dict(ankle_stiffness=-1.0), "ankle_stiffness"),
    (dict(offset_bounds=(0.2, -0.2)), "offset_bounds"),
    (dict(offset_bounds=(-0.2, 0.5)), "offset_bounds"),
    (dict(prosthetic_foot_mass=0.0), "prosthetic_foot_mass"),
    (dict(planar="yes"), "planar"),
    (dict(solver_iterations=0), "solver_iterations"),
  ],
)
def test_bad_config_raises(kwargs, match):
  with pytest.raises(ValueError, match=match):
    M.ModelConfig(**kwargs)


def test_layout_mismatch_raises(intact):
  _, m = intact
  with pytest.raises(ValueError, match="pros_tibia_r"):
    M.layout(m, M.ModelConfig())


def test_the_empty_prefix_warning_is_silenced_and_nothing_else(capfd):
  """MuJoCo's harmless "Attaching a spec with an empty prefix" (C stderr and a Python warning)
  is not shown when a world is built; other output on fd 2 inside the guard still is."""
  import os
  import warnings

  from mpipjax.sim import world as world_lib

  with warnings.catch_warnings(record=True) as seen:
    warnings.simplefilter("always")
    world_lib.make_world(M.ModelConfig(visual_meshes=False))
  err = capfd.readouterr().err
  assert "empty prefix" not in err
  assert not [w for w in seen if "empty prefix" in str(w.message)]
  with M.quiet_empty_prefix():
    os.write(2, b"WARNING: Attaching a spec with an empty prefix may ...\nsomething else\n")
  assert capfd.readouterr().err == "something else\n"
