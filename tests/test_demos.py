"""Tests of the training-data pipeline and its prosthesis policy."""

import numpy as np
import pytest

from mpipjax import data as data_lib
from mpipjax.sim import demos as D
from mpipjax.sim import prosthesis as P


def test_stride_offset_policy_is_bounded_and_resamples_per_stride():
  pol = P.StrideOffsetPolicy(quasi_passive=0.0, random=0.1, bounds=(-0.2, 0.2), seed=3)
  pol.reset(3)
  none = np.zeros(3, bool)
  first = pol(0.0, none)
  assert np.allclose(pol(0.05, none), first)  # no strike: the random part is held
  vals = [first]
  for k in range(1, 400):
    strike = np.array([k % 110 == 0, False, k % 90 == 0])
    vals.append(pol(k * 0.01, strike))
  vals = np.array(vals)
  assert vals.min() >= -0.1 and vals.max() <= 0.1
  # Walker 1 never strikes: its offset never changes; walkers 0 and 2 get new offsets per stride.
  assert np.ptp(vals[:, 1]) == 0.0
  assert len(np.unique(vals[:, 0])) == 1 + 399 // 110
  assert len(np.unique(vals[:, 2])) == 1 + 399 // 90
  with pytest.raises(ValueError, match="random"):
    P.StrideOffsetPolicy(random=-1.0)


def test_stride_offset_policy_knots_vary_within_the_stride_and_stay_continuous():
  K = 4
  pol = P.StrideOffsetPolicy(
    quasi_passive=0.0, random=0.1, bounds=(-0.2, 0.2), seed=1, first_stride=1.0, knots=K
  )
  pol.reset(2)
  vals = []
  for k in range(300):
    strike = np.array([k in (100, 200), False])
    vals.append(pol(k * 0.01, strike))
  vals = np.array(vals)
  assert vals.min() >= -0.1 and vals.max() <= 0.1
  # Within a stride: piecewise linear through K + 1 knots (phase 1/K = 25 samples here).
  seg = vals[100:126, 0]
  np.testing.assert_allclose(np.diff(seg, 2), 0.0, atol=1e-12)  # one segment: a straight line
  assert np.ptp(vals[100:200, 0]) > 0.02  # the shape varies in a stride
  # Continuous across heel strikes: the new stride starts where the old one ended.
  assert abs(vals[200, 0] - vals[199, 0]) < 0.1 / 25 * 1.01 + 1e-12
  # Walker 1 never strikes: after its first stride (phase 1) its offset holds the last knot.
  assert np.ptp(vals[101:, 1]) == 0.0
  # knots = 0 draws exactly the per-stride constants of before (same random stream).
  a, b = P.StrideOffsetPolicy(random=0.1, seed=4), P.StrideOffsetPolicy(random=0.1, seed=4, knots=0)
  a.reset(3), b.reset(3)
  np.testing.assert_array_equal(a(0.0, np.ones(3, bool)), b(0.0, np.ones(3, bool)))
  with pytest.raises(ValueError, match="knots"):
    P.StrideOffsetPolicy(knots=-1)
  with pytest.raises(ValueError, match="random_knots"):
    D.SimulateConfig(random_knots=1.5)


def test_quasi_passive_curve_pushes_off_in_late_stance():
  pol = P.StrideOffsetPolicy(quasi_passive=0.15, random=0.0, bounds=(-0.2, 0.2), first_stride=1.0)
  pol.reset(1)
  pol(0.0, np.array([True]))
  offs = np.array([pol(k * 0.01, np.array([False]))[0] for k in range(1, 100)])
  # Plantarflexed offset (negative) peaking at half the stride, ~0 early in stance and in swing.
  assert np.argmin(offs) + 1 == 50
  assert offs.min() == pytest.approx(-0.15, abs=1e-3)
  assert abs(offs[5]) < 1e-3 and abs(offs[90]) < 1e-3


def test_simulate_config_rejects_bad_values():
  with pytest.raises(ValueError, match="walkers"):
    D.SimulateConfig(walkers=0)
  with pytest.raises(ValueError, match="min_stride"):
    D.SimulateConfig(min_stride=2.5)
  with pytest.raises(ValueError, match="config"):
    D.simulate("amputee")


def test_simulate_writes_valid_demonstrations(tmp_path):
  out = tmp_path / "demos.npz"
  cfg = D.SimulateConfig(
    params="amputee", walkers=2, duration=9.0, threads=1, out=str(out), skip_strides=1, seed=1
  )
  demos = D.simulate(cfg)
  back = data_lib.Demonstrations.load_npz(out)
  assert len(back) == len(demos) >= 2
  assert back.schema == demos.schema
  names = back.schema.names
  for g in ("observed", "latent", "control"):
    assert back.schema.group_indices(g)
  assert back.sample_rate == 100.0
  # Strides are 0.4-2 s, start at a prosthetic heel strike (the prosthetic foot loaded early on).
  heel = names.index("heel_force_r")
  toe = names.index("toe_force_r")
  off = names.index("prosthesis_offset")
  for a in back.trajectories:
    assert 40 <= a.shape[0] <= 200
    assert np.all(np.isfinite(a))
    assert a[:5, heel].max() + a[:5, toe].max() > 50.0
    assert np.all(np.abs(a[:, off]) <= 0.2 + 1e-9)
  assert (tmp_path / "demos.json").exists()
