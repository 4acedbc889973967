"""Walker demonstrations' knee loads by inverse dynamics (``demos.knee_load``) vs the simulator."""

import mujoco
import numpy as np
import pytest

from mpipjax import config as config_lib
from mpipjax import demonstrations
from mpipjax.biomech import augment as A
from mpipjax.sim import demos as D
from mpipjax.sim import model as M
from mpipjax.sim import sensors as S


def _rel_rmse(est, ref):
  return np.sqrt(np.mean((est - ref) ** 2)) / np.sqrt(np.mean(ref**2))


def test_estimate_is_exact_at_the_physics_rate():
  """A landing sampled at every physics step (where the second difference of positions is the
  step's acceleration): the estimate reproduces the simulator's knee channels, so their
  conventions (signs, axes, anchors, the muscle pull of the contact channels) match.
  Measured: forces 0.04-0.35 %, moments ~2 % (the angular acceleration's wider stencil)."""
  cfg = M.ModelConfig(variant="amputee", visual_meshes=False)
  m = M.build_model(cfg)
  lay, slay = M.layout(m, cfg), S.sensor_layout(m, cfg)
  qpos, qvel = M.initial_state(
    m,
    cfg,
    joints={"hip_flexion_r": 0.3, "knee_angle_r": -0.3, "hip_flexion_l": -0.2},
    forward_speed=1.0,
    ground_clearance=0.03,
  )
  d = mujoco.MjData(m)
  d.qpos[:], d.qvel[:] = qpos, qvel
  d.ctrl[list(lay.muscle_ctrl)] = 0.1
  spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
  state = np.zeros(mujoco.mj_stateSize(m, spec))
  states, samples = [], []
  for _ in range(200):
    mujoco.mj_forward(m, d)
    samples.append(S.read_mujoco(m, d, slay))
    mujoco.mj_getState(m, d, state, spec)
    states.append(state.copy())
    mujoco.mj_step(m, d)
  states, samples = np.array(states), np.array(samples, float)
  names = list(slay.channel_names)
  est = A.knee_loads(m, lay, states, samples, names, m.opt.timestep)
  assert set(est) == set(A.estimated_channels(names))  # the planar model's (no frontal plane)
  assert set(A.estimated_channels(names)) < set(A.ESTIMATED)
  sl = slice(1, -1)  # the record's end samples have no outer neighbour
  for c, v in est.items():
    ref = samples[:, names.index(c)]
    assert _rel_rmse(v[sl], ref[sl]) < (0.05 if "moment" in c else 0.01), c
  # a landing: the prosthetic knee carries > 2 BW at impact, both feet leave and touch
  assert samples[:, names.index("knee_reaction_vertical_r")].max() > 1500.0
  assert (samples[:, names.index("grf_z_r")] == 0).sum() > 20
  # simulator: the samples themselves; a bad value is named
  assert A.with_knee_loads("simulator", m, lay, states, samples, names, 0.002) is samples
  with pytest.raises(ValueError, match="knee_load: expected one of"):
    A.with_knee_loads("mocap", m, lay, states, samples, names, 0.002)
  keep = [i for i, c in enumerate(names) if c != "grf_x_r"]
  with pytest.raises(ValueError, match=r"force-plate channels \['grf_x_r'\]"):
    A.knee_loads(m, lay, states, samples[:, keep], [names[i] for i in keep], 0.002)
  with pytest.raises(ValueError, match="states"):
    A.knee_loads(m, lay, states[:10], samples, names, 0.002)


@pytest.fixture(scope="module")
def walker_check():
  cfg = D.SimulateConfig(
    params="amputee", walkers=2, duration=6.0, threads=1, skip_strides=1, seed=1
  )
  return A.cross_check_walker(cfg)


def test_walker_knee_loads_by_inverse_dynamics_agree_with_the_simulator(walker_check):
  """Short walker demonstrations (2 walkers x 6 s, 6 strides), force plates + motion capture at
  the 100 Hz demonstration rate. With the simulator's own accelerations the same inverse
  dynamics agrees to 1e-7 (forces): what is left is the finite differences at 100 Hz, largest
  where a foot lands or leaves between two samples.

  Measured here (relative RMSE, correlation; prosthetic r / intact l): vertical knee reaction
  1.5 % / 4.7 %, r = 0.9998 / 0.998; axial 0.9 % / 4.3 %; vertical knee contact 0.5 % / 1.4 %;
  AP force 18 % / 19 %, r = 0.983 / 0.980; sagittal moment 19 % / 16 %, r = 0.979 / 0.984.
  4 walkers x 20 s (62 strides, seed 0) give the same: vertical 1.7 % / 3.3 %, AP 20 % / 18 %,
  moment 21 % / 17 %. The bounds leave about 1.7x the worst measured value: the vertical force
  (the paper's knee load) within the paper's 5 % cross-check on the prosthetic side and < 8 %
  on both; the contact force (what the IP's knee channel is) < 3 %."""
  rep, ref, est = walker_check
  assert len(ref) >= 4 and ref.schema == est.schema
  names = list(ref.schema.names)
  assert set(rep) == set(A.estimated_channels(names))
  # every other channel is the simulator's, bit for bit; the estimated ones are not
  others = [i for i, c in enumerate(names) if c not in A.ESTIMATED]
  for a, b in zip(ref.trajectories, est.trajectories):
    np.testing.assert_array_equal(a[:, others], b[:, others])
  assert all(r["rmse"] > 0 for r in rep.values())
  for s in "rl":
    assert rep[f"knee_reaction_vertical_{s}"]["relative_rmse"] < 0.08
    assert rep[f"knee_reaction_vertical_{s}"]["correlation"] > 0.995
    assert rep[f"knee_reaction_axial_{s}"]["relative_rmse"] < 0.08
    assert rep[f"knee_contact_vertical_{s}"]["relative_rmse"] < 0.03
    assert rep[f"knee_contact_axial_{s}"]["relative_rmse"] < 0.03
    for c in ("knee_reaction_ap", "knee_moment"):
      assert rep[f"{c}_{s}"]["relative_rmse"] < 0.35, c
      assert rep[f"{c}_{s}"]["correlation"] > 0.95, c
  assert rep["knee_reaction_vertical_r"]["relative_rmse"] < 0.05
  # the loads are walking loads (> 1 BW vertical at the knee in stance)
  assert rep["knee_reaction_vertical_r"]["reference_rms"] > 300.0


def test_cross_check_needs_the_same_demonstrations(walker_check):
  _, ref, est = walker_check
  with pytest.raises(ValueError, match="estimate: expected the reference's demonstrations"):
    A.cross_check(ref, type(est)(est.schema, est.trajectories[:-1], est.sample_rate))
  with pytest.raises(ValueError, match="channels: unknown"):
    A.cross_check(ref, est, ["knee_force"])
  same = A.cross_check(ref, ref, ["knee_reaction_vertical_r"])
  assert same["knee_reaction_vertical_r"]["rmse"] == 0.0


def test_knee_load_option(monkeypatch):
  assert config_lib.Config().demos.knee_load == "simulator"
  with pytest.raises(ValueError, match=r"demos.knee_load: expected one of 'simulator', "):
    config_lib.load(None, ["demos.source=walker", "demos.knee_load=mocap"])
  with pytest.raises(ValueError, match=r"demos.knee_load: 'inverse_dynamics' needs source"):
    config_lib.load(None, ["demos.knee_load=inverse_dynamics"])
  with pytest.raises(ValueError, match="knee_load: expected one of"):
    D.SimulateConfig(knee_load="mocap")
  cfg = config_lib.load(None, ["demos.source=walker", "demos.knee_load=inverse_dynamics"])
  seen = []
  monkeypatch.setattr(D, "simulate", lambda c: seen.append(c))
  demonstrations.from_config(cfg)
  assert seen[0].knee_load == "inverse_dynamics"
  with pytest.raises(ValueError, match="demos.knee_load: 'inverse_dynamics' needs walker"):
    demonstrations.from_config(cfg, source="synthetic")
