"""Newton–Euler inverse dynamics of the knee vs the simulator's own knee force."""

import numpy as np
import pytest

from mpipjax.biomech import inverse_dynamics as ID
from mpipjax.sim import model as M
from mpipjax.sim import tracked_motion as R

LATERAL = np.array([0.0, -1.0, 0.0])


@pytest.fixture(scope="module")
def march():
  cfg = M.ModelConfig()
  m = M.build_model(cfg)
  return cfg, m, M.layout(m, cfg), R.tracked_motion_mujoco(m, cfg, 2.8)


def _id(m, lay, mo, s):
  dt = m.opt.timestep
  foot, shank = ID.segments(m, lay, s)
  fk = ID.kinematics(mo.xipos[:, foot.body_ids], mo.ximat[:, foot.body_ids], dt)
  sk = ID.kinematics(mo.xipos[:, shank.body_ids], mo.ximat[:, shank.body_ids], dt)
  f = mo.sphere_force[:, 2 * s : 2 * s + 2]  # force plate: the foot's contact forces
  grf = f.sum(axis=1)
  w = f[..., 2]
  cop = np.where(
    w.sum(1, keepdims=True) > 1e-9,
    (w[..., None] * mo.sphere_point[:, 2 * s : 2 * s + 2]).sum(1)
    / np.maximum(w.sum(1, keepdims=True), 1e-9),
    mo.sphere_point[:, 2 * s],
  )
  return ID.foot_shank(
    grf, cop, foot, fk, shank, sk, mo.xanchor[:, lay.ankle_jnt[s]], mo.xanchor[:, lay.knee_jnt[s]]
  ), grf


@pytest.mark.parametrize("side", [0, 1], ids=["prosthetic", "intact"])
def test_knee_force_matches_simulator_within_5_percent(march, side):
  """Marching in place (alternating single stance, heel strikes, swing): ID from GRF, COP and
  finite-difference segment kinematics vs the simulator's intersegmental knee force
  (cfrc_int after rne_postconstraint). Measured: ~0.03-0.05 % RMS (force), ~1-2 % (moment)."""
  cfg, m, lay, mo = march
  loads, grf = _id(m, lay, mo, side)
  names = mo.channel_names
  sl = slice(2, -2)  # finite differences need both neighbours
  rel = lambda est, ref: np.sqrt(np.mean((est - ref)[sl] ** 2)) / np.sqrt(np.mean(ref[sl] ** 2))
  sd = "rl"[side]
  vert = mo.values[:, names.index(f"knee_reaction_vertical_{sd}")]
  ap = mo.values[:, names.index(f"knee_reaction_ap_{sd}")]
  mom = mo.values[:, names.index(f"knee_moment_{sd}")]
  assert rel(-loads.knee_force[:, 2], vert) < 0.05
  assert rel(loads.knee_force[:, 0], ap) < 0.05
  assert rel(loads.knee_moment @ LATERAL, mom) < 0.05
  # the motion loads and unloads this leg: stance and swing are both in the record
  assert vert.max() > 500.0 and (grf[:, 2] == 0).sum() > 100


def test_static_segments_give_weight_minus_grf():
  """No motion: F_knee = (m_foot + m_shank) g_up - GRF exactly, whatever the inertias."""
  cfg = M.ModelConfig(variant="intact")
  m = M.build_model(cfg)
  lay = M.layout(m, cfg)
  foot, shank = ID.segments(m, lay, 0)
  T = 5
  still = lambda seg: ID.kinematics(
    np.ones((T, seg.mass.size, 3)), np.tile(np.eye(3), (T, seg.mass.size, 1, 1)), 0.01
  )
  grf = np.tile([10.0, 0.0, 400.0], (T, 1))
  pts = np.zeros((T, 3))
  loads = ID.foot_shank(grf, pts, foot, still(foot), shank, still(shank), pts, pts + [0, 0, 0.4])
  total = foot.mass.sum() + shank.mass.sum()
  np.testing.assert_allclose(loads.knee_force, np.tile([-10.0, 0.0, total * 9.81 - 400.0], (T, 1)))
  assert foot.mass.sum() == pytest.approx(0.1 + 1.25 + 0.2166)
  with pytest.raises(ValueError, match="expected shape"):
    ID.foot_shank(grf[:3], pts, foot, still(foot), shank, still(shank), pts, pts)
