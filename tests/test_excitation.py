"""Tests of the training prosthesis's "shape" excitation (both twins), its config and wiring."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax import config, primitives
from mpipjax import data as data_lib
from mpipjax.config import ShapeExcitation
from mpipjax.sim import demos as D
from mpipjax.sim import prosthesis as P

SHAPE = ShapeExcitation(
  amplitude=0.06, timing=0.05, log_width=0.3, stance=0.04, swing=0.03, knots=2, knot_amplitude=0.02
)


def _policy(**kw):
  kw = dict(quasi_passive=0.1, bounds=(-0.2, 0.2), first_stride=1.0, excitation="shape") | kw
  return P.StrideOffsetPolicy(**kw)


def test_shape_twins_command_the_same_curve_given_the_same_draws():
  """NumPy and in-program policies: the same strides' bookkeeping and, with the same curve
  parameters, the same offsets; each commands clip(shape_curve(phase, p)) of its own draws."""
  pol = _policy(shape=SHAPE, bounds=(-0.15, 0.15))
  pol.reset(3)
  with jax.enable_x64(True):
    s = pol.with_mask(np.array([True, True, False])).jax_start(3)
    s = dict(s, p=jnp.asarray(pol.p))  # the NumPy policy's first draws
    values = np.asarray(s["shape_values"])
    np.testing.assert_array_equal(values, pol.values)
    last = pol.p[0, -1]
    for k in range(260):
      t = k * 0.01
      strike = np.array([k in (30, 140, 250), k == 110, k == 50])
      want = pol(t, strike)
      got, s = P.StrideOffsetPolicy.jax_step(s, jnp.float64(t), jnp.asarray(strike))
      got = np.asarray(got)
      np.testing.assert_allclose(np.asarray(s["t_strike"]), pol.t_strike, atol=1e-12)
      np.testing.assert_allclose(np.asarray(s["period"]), pol.period, atol=1e-12)
      # each twin commands the bounded curve of its own parameters
      phi = np.clip((t - pol.t_strike) / pol.period, 0.0, 1.0)
      own = np.clip(P.shape_curve(phi, np.asarray(s["p"]), values), -0.15, 0.15)
      np.testing.assert_allclose(got[:2], own[:2], atol=1e-12, err_msg=str(k))
      assert got[2] == 0.0  # masked out
      np.testing.assert_allclose(
        want, np.clip(P.shape_curve(phi, pol.p, values), -0.15, 0.15), atol=1e-15
      )
      if not strike.any():  # the same parameters: the same offsets
        np.testing.assert_allclose(got[:2], want[:2], atol=1e-12, err_msg=str(k))
      # the noise's first knot continues the previous stride's last one
      if strike[0]:
        assert pol.p[0, P.KNOT0] == last and float(s["p"][0, P.KNOT0]) == last
      last = pol.p[0, -1]
      s = dict(s, p=jnp.asarray(pol.p))  # the same draws from here on
  assert np.abs(want).max() <= 0.15


def test_shape_curve_is_the_same_function_in_numpy_and_jax():
  rng = np.random.default_rng(0)
  values = P.shape_values(0.1, SHAPE)
  p = P.shape_params(rng.uniform(-1, 1, (50, P.n_shape_params(SHAPE.knots))), values)
  phi = rng.uniform(0, 1, 50)
  with jax.enable_x64(True):
    pj = np.asarray(P.shape_params(jnp.asarray(rng.uniform(-1, 1, p.shape)), jnp.asarray(values)))
    assert pj.shape == p.shape
    got = np.asarray(P.shape_curve(jnp.asarray(phi), jnp.asarray(p), jnp.asarray(values), jnp))
  np.testing.assert_allclose(got, P.shape_curve(phi, p, values), atol=1e-15)


def _moments(p, qp, shape):
  """(mean, sd) of each drawn parameter, and what the config says they should be."""
  cols = [
    p[:, P.AMPLITUDE],
    p[:, P.CENTRE],
    np.log(p[:, P.WIDTH] / P.BUMP_WIDTH),
    p[:, P.STANCE],
    p[:, P.SWING],
  ]
  half = [shape.amplitude, shape.timing, shape.log_width, shape.stance, shape.swing]
  means = [qp, P.BUMP_CENTRE, 0.0, 0.0, 0.0]
  return cols, half, means


@pytest.mark.parametrize("twin", ["numpy", "jax"])
def test_shape_draws_have_the_configured_distribution(twin):
  n, strides = 500, 8
  pol = _policy(shape=SHAPE, seed=3)
  draws = []
  if twin == "numpy":
    pol.reset(n)
    draws.append(pol.p.copy())
    for k in range(1, strides):
      pol(k * 1.1, np.ones(n, bool))
      draws.append(pol.p.copy())
  else:
    with jax.enable_x64(True):
      s = pol.jax_start(n)
      draws.append(np.asarray(s["p"]))
      for k in range(1, strides):
        _, s = P.StrideOffsetPolicy.jax_step(s, jnp.float64(k * 1.1), jnp.ones(n, bool))
        draws.append(np.asarray(s["p"]))
  p = np.concatenate(draws)  # 4000 strides
  cols, half, means = _moments(p, 0.1, SHAPE)
  for x, h, m in zip(cols, half, means):
    sd = h / np.sqrt(3.0)  # U(m - h, m + h)
    assert abs(x.mean() - m) < 5 * sd / np.sqrt(len(x)) + 1e-15
    assert np.std(x) == pytest.approx(sd, rel=0.05)
    assert x.min() >= m - h - 1e-12 and x.max() <= m + h + 1e-12
  knots = p[len(p) // strides :, P.KNOT0 + 1 :]  # the drawn knots (the first continues)
  assert np.std(knots) == pytest.approx(SHAPE.knot_amplitude / np.sqrt(3.0), rel=0.05)
  # independent parameters
  corr = np.corrcoef(np.stack(cols))
  assert np.abs(corr - np.eye(5)).max() < 0.1


def test_shape_mean_curve_is_the_quasi_passive_curve_up_to_the_jitter():
  phi = np.linspace(0.0, 1.0, 201)
  exact = ShapeExcitation(timing=0.0, log_width=0.0, amplitude=0.07, stance=0.05, swing=0.05)
  np.testing.assert_allclose(
    P.shape_mean_curve(phi, 0.1, exact), 0.1 * P.stride_offset_curve(phi), atol=1e-15
  )
  # Monte Carlo mean of the curve over draws (no clipping) against the quadrature
  rng = np.random.default_rng(1)
  values = P.shape_values(0.1, SHAPE)
  p = P.shape_params(rng.uniform(-1, 1, (40000, P.n_shape_params(SHAPE.knots))), values)
  curves = np.stack([P.shape_curve(np.full(len(p), f), p, values) for f in phi])
  np.testing.assert_allclose(curves.mean(1), P.shape_mean_curve(phi, 0.1, SHAPE), atol=2e-3)
  lo, hi = P.shape_reach(0.1, SHAPE)
  assert lo <= curves.min() and curves.max() <= hi
  assert lo == pytest.approx(-0.1 - 0.06 - 0.04 - 0.02)
  # an all-zero shape excitation is the quasi-passive curve of the offset excitation
  zero = ShapeExcitation(amplitude=0.0, timing=0.0, log_width=0.0, stance=0.0, swing=0.0)
  a, b = _policy(shape=zero), _policy(excitation="offset", random=0.0)
  a.reset(2), b.reset(2)
  for k in range(150):
    strike = np.array([k in (10, 120), k == 70])
    np.testing.assert_allclose(a(k * 0.01, strike), b(k * 0.01, strike), atol=1e-15)


def test_shape_levels_blend_from_stance_to_swing_at_toe_off():
  sh = ShapeExcitation(amplitude=0.0, timing=0.0, log_width=0.0, stance=0.05, swing=0.05)
  values = P.shape_values(0.0, sh)  # no bump
  p = np.array([[0.0, 0.5, 0.07, 0.03, -0.04]])
  at = lambda f: float(P.shape_curve(np.array([f]), p, values)[0])
  assert at(0.1) == at(0.549) == pytest.approx(0.03)
  assert at(0.651) == at(1.0) == pytest.approx(-0.04)
  assert at(0.6) == pytest.approx(-0.005)
  ramp = [at(f) for f in np.linspace(0.55, 0.65, 21)]
  assert np.all(np.diff(ramp) < 0)  # monotone from one level to the other


def test_offset_excitation_is_the_default_and_unchanged():
  a = P.StrideOffsetPolicy(quasi_passive=0.1, random=0.05, seed=2, knots=3)
  b = P.StrideOffsetPolicy(quasi_passive=0.1, random=0.05, seed=2, knots=3, excitation="offset")
  a.reset(4), b.reset(4)
  for k in range(300):
    strike = np.array([k % 105 == 0, k % 97 == 0, False, k % 120 == 0])
    np.testing.assert_array_equal(a(k * 0.01, strike), b(k * 0.01, strike))
  with jax.enable_x64(True):
    s = P.StrideOffsetPolicy(random=0.05).jax_start(2)
  assert "p" not in s and "shape_values" not in s
  assert D.SimulateConfig().excitation == config.DemosConfig().excitation == "offset"


def test_bad_excitations_name_the_key():
  with pytest.raises(ValueError, match="excitation"):
    P.StrideOffsetPolicy(excitation="shapes")
  with pytest.raises(ValueError, match="shape.knots"):
    P.StrideOffsetPolicy(excitation="shape", knots=2)
  with pytest.raises(ValueError, match="shape"):
    P.StrideOffsetPolicy(excitation="shape", shape=dict(amplitude=0.1))
  with pytest.raises(ValueError, match="^excitation"):
    D.SimulateConfig(excitation="bump")
  with pytest.raises(ValueError, match="random_knots"):
    D.SimulateConfig(excitation="shape", random_knots=2)
  for override, message in [
    ("demos.excitation=bump", r"demos.excitation: expected one of 'offset', 'shape'"),
    ("demos.shape.timing=0.5", r"demos.shape.timing: expected a value < 0.5"),
    ("demos.shape.amplitude=-0.1", r"demos.shape.amplitude: expected a value >= 0"),
    ("demos.shape.toe_off=1.2", r"demos.shape.toe_off: expected a phase in \(0, 1\)"),
    ("demos.shape.transition=0.9", r"demos.shape.transition: expected > 0"),
    ("demos.shape.knots=-1", r"demos.shape.knots: expected a value >= 0"),
    ("demos.shape.knots=1.5", r"demos.shape.knots: expected int"),
    ("demos.shape.knot_amplitude=0.01", r"demos.shape.knot_amplitude: 0.01 needs knots >= 1"),
    ("demos.shape.width=0.1", r"unknown config key 'demos.shape.width'"),
  ]:
    with pytest.raises(ValueError, match=message):
      config.load(None, [override])
  with pytest.raises(ValueError, match="demos.random_knots"):
    config.load(None, ["demos.excitation=shape", "demos.random_knots=2"])
  with pytest.raises(ValueError, match="demos.shape.knots: expected an integer"):
    ShapeExcitation(knots=True)


def test_shape_section_from_toml(tmp_path):
  path = tmp_path / "c.toml"
  path.write_text('[demos]\nexcitation = "shape"\n[demos.shape]\namplitude = 0.08\nknots = 3\n')
  cfg = config.load(path)
  assert cfg.demos.excitation == "shape"
  assert cfg.demos.shape == ShapeExcitation(amplitude=0.08, knots=3)
  assert config.load(None, ["demos.shape.swing=0.02"]).demos.shape.swing == 0.02


def test_demos_config_reaches_the_simulation(monkeypatch):
  from mpipjax import demonstrations

  seen = []
  monkeypatch.setattr(D, "simulate", seen.append)
  cfg = config.load(
    None, ["demos.source=walker", "demos.excitation=shape", "demos.shape.stance=0.02"]
  )
  demonstrations.from_config(cfg)
  assert seen[-1].excitation == "shape" and seen[-1].shape == ShapeExcitation(stance=0.02)
  demonstrations.from_config(config.load(None, ["demos.source=walker"]))
  assert seen[-1].excitation == "offset" and seen[-1].shape == ShapeExcitation()


def _control_demos(curves):
  """Demonstrations whose control channel is `curves` (a list of (T,) arrays)."""
  sch = data_lib.Schema(
    (
      data_lib.Channel("a", "observed", "x"),
      data_lib.Channel("b", "latent", "x"),
      data_lib.Channel("prosthesis_offset", "control", "rad"),
    )
  )
  rng = np.random.default_rng(0)
  trajs = tuple(np.stack([rng.normal(size=len(c)), rng.normal(size=len(c)), c], 1) for c in curves)
  return data_lib.Demonstrations(sch, trajs, 100.0)


def test_control_variance_fractions():
  rng = np.random.default_rng(2)
  phi = np.linspace(0.0, 1.0, 100)
  qp = 0.1 * P.stride_offset_curve(phi)
  shifted = _control_demos([qp + rng.uniform(-0.05, 0.05) for _ in range(40)])
  r = D.control_variance_fractions(shifted)
  assert r["strides"] == 40 and r["channels"] == ["prosthesis_offset"] and len(r["fractions"]) == 10
  assert r["fractions"][0] > 0.99 and r["uniform_shift"] > 0.99
  assert sum(r["fractions"]) == pytest.approx(1.0)
  bumps = _control_demos([qp * (1 + rng.uniform(-0.5, 0.5)) for _ in range(40)])
  r = D.control_variance_fractions(bumps)
  assert r["fractions"][0] > 0.99 and r["uniform_shift"] < 0.5
  # an IP fitted on them gives the same numbers
  model = primitives.fit(bumps)
  assert D.control_variance_fractions(model) == r
  with pytest.raises(ValueError, match="source"):
    D.control_variance_fractions(np.zeros((3, 10)))


def test_simulate_records_the_shape_excitation(tmp_path):
  out = tmp_path / "demos.npz"
  sh = ShapeExcitation(amplitude=0.05, stance=0.03, swing=0.03)
  cfg = D.SimulateConfig(walkers=2, duration=9.0, threads=1, out=str(out), skip_strides=1, seed=1)
  cfg = dataclasses.replace(cfg, excitation="shape", shape=sh)
  demos = D.simulate(cfg)
  assert len(demos) >= 2
  meta = json.loads((tmp_path / "demos.json").read_text())
  assert meta["config"]["excitation"] == "shape" and meta["config"]["shape"]["amplitude"] == 0.05
  exc = meta["excitation"]
  assert exc["mode"] == "shape" and exc["stance"] == 0.03 and exc["may_clip"] is False
  assert exc["mean_curve_peak"] == pytest.approx(-0.1, abs=0.01)
  assert meta["control_variance"]["strides"] == len(demos)
  off = demos.schema.names.index("prosthesis_offset")
  assert all(np.abs(a[:, off]).max() <= 0.2 + 1e-9 for a in demos.trajectories)
