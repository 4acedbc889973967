"""The best-fixed-curve yardstick: its curve family and its CMA-ES search on a synthetic plant."""

import numpy as np
import pytest

from mpipjax.eval import best_curve as bc


def test_the_family_holds_the_quasi_passive_curve_and_is_continuous_across_heel_strike():
  phi = np.linspace(0, 1, bc.CURVE_POINTS)
  qp = bc.curve(bc.quasi_passive_shape(0.1))
  np.testing.assert_allclose(qp, -0.1 * np.exp(-(((phi - 0.5) / 0.07) ** 2)), atol=1e-15)
  levels = bc.curve(bc.CurveShape(0.0, 0.5, 0.07, -0.05, 0.1))
  assert levels[0] == pytest.approx(levels[-1])  # stance level again at the next heel strike
  np.testing.assert_allclose(levels[phi < 0.55], -0.05)
  np.testing.assert_allclose(levels[(phi > 0.7) & (phi < 0.9)], 0.1)
  assert np.all(np.abs(np.diff(levels)) < 0.03)  # smooth ramps, no jump
  np.testing.assert_array_equal(
    bc.curve(bc.CurveShape(0.3, 0.5, 0.1, 0, 0), (-0.2, 0.2)).max(), 0.2
  )
  with pytest.raises(ValueError, match="width > 0"):
    bc.curve(bc.CurveShape(0.1, 0.5, 0.0, 0, 0))


def test_decode_stays_in_the_box_and_inverts_encode():
  rng = np.random.default_rng(0)
  for x in rng.normal(scale=3.0, size=(200, 5)):
    s = bc.decode(x)
    for v, (lo, hi) in zip(s, bc.BOX.values()):
      assert lo <= v <= hi
  s = bc.CurveShape(0.05, 0.45, 0.09, -0.02, 0.03)
  np.testing.assert_allclose(bc.decode(bc.encode(s)), s, rtol=1e-12)
  with pytest.raises(ValueError, match="strictly inside the search box"):
    bc.encode(bc.CurveShape(0.5, 0.5, 0.07, 0, 0))
  with pytest.raises(ValueError, match="x: expected 5 finite numbers"):
    bc.decode(np.zeros(4))


def test_cma_search_finds_a_known_optimum_and_never_returns_an_inadmissible_curve():
  pytest.importorskip("evosax")
  target = bc.CurveShape(0.08, 0.55, 0.1, -0.03, 0.05)
  want = bc.curve(target)
  calls = []

  def plant(xs):  # a synthetic plant: cost = distance of the curve from the target curve
    calls.append(len(xs))
    curves = np.stack([bc.curve(bc.decode(x)) for x in xs])
    cost = 100 * np.mean((curves - want) ** 2, axis=1) / np.mean(want**2)
    admissible = np.array([bc.decode(x).swing < 0.15 for x in xs])
    return cost, admissible

  res = bc.cma_search(plant, np.zeros(5), sigma=0.5, population=12, generations=40, seed=1)
  found = bc.decode(res.x)
  assert res.admissible and res.cost < 0.5
  np.testing.assert_allclose(bc.curve(found), want, atol=0.01)
  assert abs(found.bump - target.bump) < 0.01 and abs(found.centre - target.centre) < 0.01
  assert res.evaluations == 1 + 12 * 40 == sum(calls)
  assert [r["generation"] for r in res.history] == list(range(41))
  assert all(a["best"] >= b["best"] for a, b in zip(res.history, res.history[1:]))

  # The optimum outside the admissible set (swing >= 0.15): the best admissible one is returned.
  far = bc.curve(target._replace(swing=0.19))

  def fenced(xs):
    curves = np.stack([bc.curve(bc.decode(x)) for x in xs])
    return np.mean((curves - far) ** 2, axis=1), np.array([bc.decode(x).swing < 0.15 for x in xs])

  res = bc.cma_search(fenced, np.zeros(5), population=8, generations=15, seed=2)
  assert res.admissible and bc.decode(res.x).swing < 0.15
  with pytest.raises(ValueError, match="population: expected an int >= 2"):
    bc.cma_search(plant, np.zeros(5), population=1)


def test_selection_grid_and_demos_engine_settings_are_checked():
  from mpipjax import config
  from mpipjax.paper import select
  from mpipjax.sim import demos as demos_lib

  grid = select.settings({"control_mahalanobis": [0.0, 1.0], "control_change": [0.1, 0.3]})
  assert grid == [
    {"control_mahalanobis": 0.0, "control_change": 0.1},
    {"control_mahalanobis": 0.0, "control_change": 0.3},
    {"control_mahalanobis": 1.0, "control_change": 0.1},
    {"control_mahalanobis": 1.0, "control_change": 0.3},
  ]
  with pytest.raises(ValueError, match="'horizon' is not a weight an MPIP row takes"):
    select.settings({"horizon": [0.3]})
  with pytest.raises(ValueError, match="--grid: expected NAME=V1,V2"):
    select._grid(["control_change"])
  with pytest.raises(ValueError, match="demos.knee_load: 'inverse_dynamics' needs the MuJoCo"):
    config.DemosConfig(engine="mjx", knee_load="inverse_dynamics")
  with pytest.raises(ValueError, match="engine: expected 'mujoco' or 'mjx'"):
    demos_lib.SimulateConfig(engine="gpu")
  cfg = config.Config(
    eval=config.EvalConfig(controllers=("passive", "best_fixed_knee"), seed=300),
    demos=config.DemosConfig(source="walker"),
  )
  from mpipjax.paper import table1

  with pytest.raises(
    ValueError, match="yardstick.seed: the best fixed curve is chosen on training"
  ):
    table1.check_config(cfg)
