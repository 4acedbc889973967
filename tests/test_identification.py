"""The identification table: the IP's predicted gains and the closed-loop measured gains, each
against a known linear plant."""

import numpy as np
import pytest

from mpipjax import config as config_lib
from mpipjax import data as data_lib
from mpipjax.eval import identification as ident
from mpipjax.primitives import fit


def _linear_ip(gain=2.0, offset=300.0, strides=200, seed=0):
  """An IP fitted on strides whose knee load is exactly ``offset + gain * u(phi)``, with random
  control curves u spanning every basis direction: its conditional mean must carry the gain."""
  from mpipjax import basis as basis_lib

  rng = np.random.default_rng(seed)
  b = basis_lib.make_basis(config_lib.BasisConfig("vonmises", 10))
  chans = (
    data_lib.Channel("heel_force_r", "observed", "N"),
    data_lib.Channel("knee_contact_vertical_r", "latent", "N"),
    data_lib.Channel("prosthesis_offset", "control", "rad"),
  )
  trajs = []
  for _ in range(strides):
    t = 100  # one length: the constant offset then has the same weights in every stride
    phi = np.linspace(0, 1, t)
    u = np.asarray(b(phi)) @ rng.normal(scale=0.02, size=10)
    heel = 500 * np.exp(-(((phi - 0.1) / 0.1) ** 2)) + rng.normal(scale=5.0, size=t)
    trajs.append(np.stack([heel, offset + gain * u, u], 1))
  demos = data_lib.Demonstrations(data_lib.Schema(chans), tuple(trajs), 100.0)
  # no prior shrinkage: it biases the conditional gain of weakly excited directions (real IPs)
  cfg = config_lib.FitConfig(basis=config_lib.BasisConfig("vonmises", 10), shrinkage=0.0)
  return fit(demos, cfg)


def test_predicted_gains_recover_a_known_linear_plant():
  model = _linear_ip(gain=2.0)
  dirs, frac = ident.control_directions(model, k=3)
  assert frac.shape == (10,) and frac[0] >= frac[1] >= frac[2] and abs(frac.sum() - 1) < 1e-9
  bump = np.exp(-(((np.linspace(0, 1, 101) - 0.5) / 0.1) ** 2))
  dirs.append(ident.curve_direction(model, bump, "bump"))
  for d in dirs:
    np.testing.assert_allclose(np.sqrt(np.mean(d.curve**2)), 1.0, rtol=1e-9)
    g = ident.predicted_gains(model, d, ["knee_contact_vertical_r"], stride_time=1.1)
    # the impulse of y = 300 + 2u over a 1.1-s stride changes by 1.1 * 2 * mean(u) per rad
    want = 1.1 * 2.0 * np.trapezoid(d.curve, dx=0.01)
    assert g["knee_contact_vertical_r"] == pytest.approx(want, rel=1e-3, abs=1e-3)
  assert np.isnan(dirs[-1].variance_fraction) and dirs[-1].demonstrated_sd > 0
  with pytest.raises(ValueError, match="stride_time"):
    ident.predicted_gains(model, dirs[0], ["knee_contact_vertical_r"], stride_time=0.0)


def test_measured_gains_recover_a_known_linear_plant_and_drop_fallen_walkers():
  rng = np.random.default_rng(1)
  n, grid = 7, np.linspace(0, 1, 101)
  kernel = 400 * np.exp(-(((grid - 0.5) / 0.08) ** 2))  # N·s per rad at each phase
  level = rng.normal(1200, 40, n)  # walkers differ; pairing removes it

  def measure(curves):
    effect = np.trapezoid(curves * kernel, dx=0.01, axis=1)  # (P,)
    knee = level[None] + effect[:, None]
    fell = np.zeros(knee.shape, bool)
    fell[1, 3] = True  # walker 3 falls under the second curve
    return {
      "knee": {"stride": knee, "second": knee},
      "fell": fell,
      "strides": np.full(knee.shape, 10),
    }

  d = ident.Direction("bump", None, np.exp(-(((grid - 0.5) / 0.1) ** 2)), 0.0, np.nan)
  base = -0.1 * np.exp(-(((grid - 0.5) / 0.07) ** 2))
  out = ident.measured_gains(measure, base, [d], 0.02, ["knee"])
  g = out["bump"]["knee"]
  want = np.trapezoid(d.curve * kernel, dx=0.01)
  assert g.mean == pytest.approx(want, rel=1e-9) and g.walkers == n - 1 and g.dropped == 1
  assert g.ci_low == pytest.approx(want, rel=1e-6) and g.ci_high == pytest.approx(want, rel=1e-6)
  with pytest.raises(ValueError, match="step"):
    ident.measured_gains(measure, base, [d], 0.0, ["knee"])


def test_identification_table_renders_every_direction():
  model = _linear_ip(gain=1.0, strides=60)
  dirs, frac = ident.control_directions(model, k=2)
  predicted = {x.name: {"knee_contact_vertical_r": 1.0} for x in dirs}
  g = ident.Gain(0.9, 0.8, 1.0, 6, 0)
  measured = {x.name: {"knee": g} for x in dirs}
  res = ident.table(model, dirs, frac, predicted, measured, 1.05, 0.03)
  md = ident.markdown(res)
  assert "| pc1 |" in md and "| pc2 |" in md and "0.9 [0.8, 1] (n 6)" in md
