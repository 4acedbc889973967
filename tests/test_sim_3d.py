"""The 3D amputee world (``planar=False``): its structure in MuJoCo and MJX, and the frontal-plane
knee channels (adduction moment, compartment split) against statics and inverse dynamics."""

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mpipjax.biomech import augment
from mpipjax.biomech import inverse_dynamics as ID
from mpipjax.biomech import knee_frontal as KF
from mpipjax.eval import results
from mpipjax.sim import model as M
from mpipjax.sim import sensors as S
from mpipjax.sim import tracked_motion as R

G = 9.81
FRONTAL = ("knee_adduction_moment", "knee_contact_adduction_moment", "knee_contact_medial")


@pytest.fixture(scope="module")
def world():
  cfg = M.ModelConfig(variant="amputee", visual_meshes=False, **M.WALKING_3D)  # the walked world
  m = M.build_model(cfg)
  return cfg, m, S.sensor_layout(m, cfg)


@pytest.fixture(scope="module")
def march(world):
  """Marching in place with a side-to-side hip sway (both knees loaded in single stance)."""
  cfg, m, _ = world

  def targets(t):
    out = R.march_targets(t)
    sway = 0.06 * np.sin(2 * np.pi * (t - 0.3) / 1.2)
    out["hip_adduction_r"], out["hip_adduction_l"] = sway, -sway
    return out

  return R.tracked_motion_mujoco(m, cfg, 2.2, targets)


def _stance(world, abduction):
  """Both feet on the floor, both hips abducted by `abduction` rad (negative: adducted; the
  model's hip_adduction_l turns the other way), the body held still."""
  cfg, m, _ = world
  targets = lambda t: {"hip_adduction_r": -abduction, "hip_adduction_l": abduction}
  return R.tracked_motion_mujoco(m, cfg, 1.2, targets)


def test_3d_model_structure(world):
  cfg, m, slay = world
  lay = slay.base
  assert m.joint("root").type == mujoco.mjtJoint.mjJNT_FREE and lay.root_pitch_qpos == -1
  for s in "rl":
    for j in ("hip_flexion", "hip_adduction", "knee_angle", "ankle_angle"):
      assert m.joint(f"{j}_{s}").type == mujoco.mjtJoint.mjJNT_HINGE, (j, s)
    with pytest.raises(KeyError):  # the walked world has no hip rotation (the paper's model)
      m.joint(f"hip_rotation_{s}")
  full = M.build_model(M.ModelConfig(variant="amputee", visual_meshes=False, planar=False))
  assert full.joint("hip_rotation_r").type == mujoco.mjtJoint.mjJNT_HINGE  # MyoLeg's, by default
  assert m.joint("mtp_angle_l").id >= 0
  with pytest.raises(KeyError):
    m.joint("mtp_angle_r")  # the prosthetic foot is one rigid body
  for b in ("pelvis", "femur_r", "pros_tibia_r", "pros_foot_r", "femur_l", "tibia_l", "calcn_l"):
    assert m.body(b).id >= 0, b
  assert m.body("pros_tibia_r").mass == pytest.approx(1.854)
  assert m.body("pros_foot_r").mass == pytest.approx(0.426)
  # 8 muscles keep the amputated thigh, 13 the intact leg (MyoLeg26), + the ankle spring
  assert len(lay.muscle_ids[0]) == 8 and len(lay.muscle_ids[1]) == 13 and m.nu == 22
  assert lay.prosthesis_actuator >= 0 and not slay.intact and not slay.planar
  names = slay.channel_names
  for s in "rl":
    for c in FRONTAL + ("knee_contact_lateral", "grf_y", "cop_y"):
      assert f"{c}_{s}" in names
  # the planar model has none of them: its medial impulse stays n/a
  planar = S.sensor_layout(M.build_model(M.ModelConfig()), M.ModelConfig())
  assert not any("adduction" in n or n.startswith("cop_y") for n in planar.channel_names)
  assert names[: len(planar.channel_names)] == planar.channel_names
  # Table 1's metrics read the moment of a 3D world (its medial knee impulse), none of a planar
  assert results.knee_adduction_channels(names) == (
    "knee_adduction_moment_r",
    "knee_adduction_moment_l",
  )
  assert results.knee_adduction_channels(planar.channel_names) is None


@functools.lru_cache(maxsize=1)
def _mjx_forward(slay):
  """One jitted MJX forward -> (channels, qacc) for every model of the world's structure
  (``opt.impratio`` is traced): the two MJX tests below share its compile."""
  from mujoco import mjx

  def read(mx, dx):
    f = mjx.forward(mx, dx)
    return S.read_mjx(mx, f, slay), f.qacc

  return jax.jit(read)


def test_3d_channels_in_mjx_equal_mujoco(world):
  # A settled stance read by MJX (jitted forward + rne_postconstraint)
  # and by MuJoCo: the same channels, frontal plane included.
  from mujoco import mjx

  cfg, m, slay = world
  d = mujoco.MjData(m)
  held = _stance(world, 0.0)  # settled on both feet
  mujoco.mj_setState(m, d, held.state[-1], mujoco.mjtState.mjSTATE_FULLPHYSICS)
  d.qacc_warmstart[:] = 0.0
  mx = mjx.put_model(m, impl="jax")
  got = np.asarray(_mjx_forward(slay)(mx, mjx.put_data(m, d, impl="jax"))[0])
  mujoco.mj_forward(m, d)
  ref = S.read_mujoco(m, d, slay)
  names = list(slay.channel_names)
  assert got.shape == ref.shape == (len(names),) and np.isfinite(got).all()
  bw = np.sum(m.body_mass) * G
  assert ref[names.index("grf_z_r")] + ref[names.index("grf_z_l")] > 0.5 * bw  # standing
  for s in "rl":
    for c in ("knee_reaction_vertical", "knee_contact_axial", "knee_contact_medial", "grf_y"):
      i = names.index(f"{c}_{s}")
      assert abs(got[i] - ref[i]) < 0.02 * bw, (c, s, got[i], ref[i])
    i = names.index(f"knee_adduction_moment_{s}")
    assert abs(got[i] - ref[i]) < 0.02 * bw * 0.05, (s, got[i], ref[i])  # 2 % BW x 5 cm


def test_harder_contact_friction_reaches_mujoco_and_mjx_alike(world):
  # ModelConfig.impratio sets the model's opt.impratio. With the settled stance sliding forward
  # (0.3 m/s), MJX's constraint accelerations equal MuJoCo's at 1 and at 10; pushed forward by
  # 0.2 BW (below mu = 1) for 0.2 s, a loaded heel creeps at 1 and holds at 10.
  import dataclasses

  from mujoco import mjx

  cfg, m, slay = world
  assert m.opt.impratio == 1.0  # MuJoCo's default: today's worlds
  hard = M.build_model(dataclasses.replace(cfg, impratio=10.0))
  assert hard.opt.impratio == 10.0 and (hard.nq, hard.nv, hard.ngeom) == (m.nq, m.nv, m.ngeom)
  held = _stance(world, 0.0).state[-1]
  creep = {}
  for model in (m, hard):
    d = mujoco.MjData(model)
    mujoco.mj_setState(model, d, held, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    d.qvel[0] = 0.3  # the free root's world x velocity: the feet slide forward
    d.qacc_warmstart[:] = 0.0
    mx, dx = mjx.put_model(model, impl="jax"), mjx.put_data(model, d, impl="jax")
    got = np.asarray(_mjx_forward(slay)(mx, dx)[1])
    mujoco.mj_forward(model, d)
    np.testing.assert_allclose(got[:3], d.qacc[:3], rtol=0.02, atol=0.05)
    mujoco.mj_setState(model, d, held, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_forward(model, d)
    heel, pelvis = model.geom("heel_l").id, model.body("pelvis").id
    x0 = d.geom_xpos[heel, 0]
    d.xfrc_applied[pelvis, 0] = 0.2 * np.sum(model.body_mass) * G
    for _ in range(int(0.2 / model.opt.timestep)):
      mujoco.mj_step(model, d)
    creep[model.opt.impratio] = abs(d.geom_xpos[heel, 0] - x0)
  assert creep[1.0] > 2e-4 and creep[10.0] < 0.1 * creep[1.0], creep


def test_adduction_moment_convention_on_a_known_load():
  # A shank standing upright, facing +x (body frame: x forward, y up, z the model's right =
  # world -y); a vertical ground force F at a point d medial of and h below the knee: the
  # external moment about the knee is varus, M_add = +F d, on either leg (internal: opposite).
  frame = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # columns x, y, z
  F, d, h = 700.0, 0.03, 0.45
  for side, medial in ((0, np.array([0.0, 1.0, 0.0])), (1, np.array([0.0, -1.0, 0.0]))):
    external = np.cross(d * medial - [0.0, 0.0, h], [0.0, 0.0, F])
    assert KF.adduction_moment(-external, frame, side) == pytest.approx(F * d)
    # and a ground force pushing the foot toward the midline is varus as well (lever h)
    external = np.cross([0.0, 0.0, -h], 100.0 * medial)
    assert KF.adduction_moment(-external, frame, side) == pytest.approx(100.0 * h)
  np.testing.assert_allclose(KF.frontal_axis(frame, 0), [1.0, 0.0, 0.0], atol=1e-12)
  np.testing.assert_allclose(KF.frontal_axis(frame, 1), [-1.0, 0.0, 0.0], atol=1e-12)


def test_adduction_moment_equals_the_statics_of_a_held_stance(world):
  # A held, still double stance, wide (hips abducted) and narrow: the simulator's external
  # adduction moment equals the statics of foot and shank, the ground force's and the
  # segments' weights' moments about the knee on the frontal axis. With the legs held rigid the
  # feet's horizontal forces dominate: a wide stance pushes the feet outward, the ground pushes
  # them toward the midline (varus, positive); a narrow one the opposite (valgus).
  cfg, m, slay = world
  lay = slay.base
  names = list(slay.channel_names)
  bw = np.sum(m.body_mass) * G
  signs = {}
  for abduction in (0.12, -0.12):
    mo = _stance(world, abduction)
    for si, s in enumerate("rl"):
      kam = mo.values[-1, names.index(f"knee_adduction_moment_{s}")]
      knee = mo.xanchor[-1, lay.knee_jnt[si]]
      f = mo.sphere_force[-1, 2 * si : 2 * si + 2]
      pts = mo.sphere_point[-1, 2 * si : 2 * si + 2]
      moment = np.cross(pts - knee, f).sum(0)
      foot, shank = ID.segments(m, lay, si)
      for seg in (foot, shank):
        for b, mass in zip(seg.body_ids, seg.mass):
          moment += np.cross(mo.xipos[-1, b] - knee, [0.0, 0.0, -mass * G])
      e = KF.frontal_axis(mo.xmat[-1, lay.tibia_body[si]], si)
      assert f[:, 2].sum() > 0.15 * bw  # standing on both feet
      assert kam == pytest.approx(moment @ e, abs=0.01 * bw * 0.05)
      right = mo.xmat[-1, lay.tibia_body[si], :, 2]
      medial_grf = f.sum(0) @ (-right if si == 0 else right)
      assert np.sign(kam) == np.sign(medial_grf) and abs(medial_grf) > 5.0
      signs[(abduction, s)] = kam
  for s in "rl":
    assert signs[(0.12, s)] > 0.01 * bw * 0.05 and signs[(-0.12, s)] < -0.01 * bw * 0.05, signs


def test_compartment_split_sums_to_the_contact_force_and_lifts_off():
  f = np.array([800.0, 800.0, 800.0, 800.0, -50.0])
  mc = np.array([0.0, 8.0, 16.0, -40.0, 5.0])
  med, lat = KF.split(f, mc, 0.04)
  np.testing.assert_allclose(med + lat, f)
  np.testing.assert_allclose(med, [400.0, 600.0, 800.0, 0.0, -25.0])  # 16/0.04 = 400: lift-off
  np.testing.assert_allclose(lat, [400.0, 200.0, 0.0, 800.0, -25.0])
  jm, jl = KF.split(jnp.asarray(f), jnp.asarray(mc), 0.04, xp=jnp)
  np.testing.assert_allclose(np.asarray(jm), med, rtol=1e-6)
  np.testing.assert_allclose(np.asarray(jl), lat, rtol=1e-6)
  with pytest.raises(ValueError, match="distance"):
    KF.split(f, mc, 0.0)


def test_march_channels_split_and_inverse_dynamics_within_5_percent(world, march):
  # The compartments sum to the knee contact force at every sample; inverse dynamics from the
  # force plates (3D GRF and COP) and segment kinematics gives the simulator's adduction moment
  # within 5 % RMS over the march (measured ~0.2-0.4 %), on both knees.
  cfg, m, slay = world
  lay = slay.base
  mo = march
  names = list(mo.channel_names)
  col = lambda c: mo.values[:, names.index(c)]
  dt = m.opt.timestep
  sl = slice(2, -2)
  rel = lambda est, ref: np.sqrt(np.mean((est - ref)[sl] ** 2)) / np.sqrt(np.mean(ref[sl] ** 2))
  for si, s in enumerate("rl"):
    np.testing.assert_allclose(
      col(f"knee_contact_medial_{s}") + col(f"knee_contact_lateral_{s}"),
      col(f"knee_contact_axial_{s}"),
      rtol=1e-5,
      atol=1e-3,
    )
    kam = col(f"knee_adduction_moment_{s}")
    assert kam.max() > 5.0 and col(f"knee_reaction_vertical_{s}").max() > 500.0
    foot, shank = ID.segments(m, lay, si)
    fk = ID.kinematics(mo.xipos[:, foot.body_ids], mo.ximat[:, foot.body_ids], dt)
    sk = ID.kinematics(mo.xipos[:, shank.body_ids], mo.ximat[:, shank.body_ids], dt)
    grf = np.stack([col(f"grf_x_{s}"), col(f"grf_y_{s}"), col(f"grf_z_{s}")], 1)
    cop = np.stack([col(f"cop_x_{s}"), col(f"cop_y_{s}"), np.zeros(len(grf))], 1)
    loads = ID.foot_shank(
      grf,
      cop,
      foot,
      fk,
      shank,
      sk,
      mo.xanchor[:, lay.ankle_jnt[si]],
      mo.xanchor[:, lay.knee_jnt[si]],
    )
    est = ID.knee_adduction_moment(loads, mo.xmat[:, lay.tibia_body[si]], si)
    assert rel(est, kam) < 0.05, (s, rel(est, kam))
    with pytest.raises(ValueError, match="shank_rot"):
      ID.knee_adduction_moment(loads, mo.xmat[:5, lay.tibia_body[si]], si)


def test_augment_estimates_the_frontal_channels_from_logged_states(world, march):
  # demos.knee_load = "inverse_dynamics" on a 3D recording sampled at 100 Hz (every 5th physics
  # step): the frontal-plane channels are replaced by estimates from the force plates and the
  # logged states (finite differences at that rate), close to the simulator's; the compartments
  # still sum to the (estimated) contact force.
  cfg, m, slay = world
  mo = march
  names = list(mo.channel_names)
  every = 5
  samples, states = mo.values[::every], mo.state[::every]
  dt = every * m.opt.timestep
  est = augment.knee_loads(m, slay.base, states, samples, names, dt)
  assert set(augment.estimated_channels(names)) == set(est)
  sl = slice(2, -2)
  rel = lambda e, r: np.sqrt(np.mean((e - r)[sl] ** 2)) / np.sqrt(np.mean(r[sl] ** 2))
  for s in "rl":
    for c in FRONTAL + ("knee_contact_lateral",):
      assert f"{c}_{s}" in est
    ref = samples[:, names.index(f"knee_adduction_moment_{s}")]
    assert rel(est[f"knee_adduction_moment_{s}"], ref) < 0.25, (
      s,
      rel(est[f"knee_adduction_moment_{s}"], ref),
    )
    np.testing.assert_allclose(
      est[f"knee_contact_medial_{s}"] + est[f"knee_contact_lateral_{s}"],
      est[f"knee_contact_axial_{s}"],
      rtol=1e-9,
      atol=1e-6,
    )
  with pytest.raises(ValueError, match="grf_y_r"):
    drop = [n for n in names if n != "grf_y_r"]
    augment.knee_loads(m, slay.base, states, samples[:, [names.index(n) for n in drop]], drop, dt)
