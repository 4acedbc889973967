"""Frozen controller: parity with the JAX MPIP controller, safety under garbage input, the file
format's refusals, and the runtime running with JAX unimportable."""

import dataclasses
import functools
import json
import os
import shutil
import subprocess
import sys
import textwrap
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mpipjax import controllers, enkf, mpc, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.costs import CostConfig
from mpipjax.export import freeze, keys, runtime
from mpipjax.export.runtime import ControllerFileError, DeviceController
from mpipjax.primitives import FitConfig, fit

RUNTIME_FILE = os.path.abspath(runtime.__file__)
LENGTH = 80  # samples per stride of the synthetic world
# The symmetry term needs an "intact ankle": the thigh angle stands in for it here.
COST = CostConfig(intact_ankle="thigh_angle")
WEIGHTS = {
  "knee_force_reduction": 1.0,
  "muscle_force_reduction": 0.2,
  "ankle_symmetry": 0.3,
  "control_change": 0.1,
}


@functools.cache
def _model(x64: bool, kind: str = "vonmises"):
  with jax.enable_x64(x64):
    return fit(
      synthetic.cyclic_demos(16, seed=0, mean_length=LENGTH), FitConfig(basis=BasisConfig(kind, 7))
    )


def _settings(model, n_candidates=12, iterations=40):
  cfg = mpc.MPCConfig(cost=COST, n_candidates=n_candidates, iterations=iterations)
  return (
    enkf.FilterConfig(update="sqrt"),
    enkf.default_params(model, phase_process_noise=0.0),
    cfg,
    mpc.default_params(model, cfg, WEIGHTS),
  )


def _fista_settings(model, n_candidates=12, iterations=200):
  """The fast solver with the Mahalanobis term (what the Table-1 model runs); 200 iterations so
  that every tick's solve has converged, in float32 too (parity then holds to rounding: the
  solver branches on active sets and restarts, so two unconverged runs, or float32 against the
  runtime's float64 before convergence, can part by more than rounding: 2e-3 of the command
  scale at 100 iterations in float32, 2e-5 at 200)."""
  cfg = mpc.MPCConfig(
    cost=COST, n_candidates=n_candidates, iterations=iterations, optimizer="fista"
  )
  weights = dict(WEIGHTS, control_mahalanobis=0.5)
  return (
    enkf.FilterConfig(update="sqrt"),
    enkf.default_params(model, phase_process_noise=0.0),
    cfg,
    mpc.default_params(model, cfg, weights),
  )


def _closed_loop_recording(ctl: DeviceController, n_ticks: int, seed: int = 5):
  """Sensors of a synthetic walker whose prosthesis control is the controller's command.

  The stream's control channel follows the last command, and the ankle angle follows the
  control, so the sensors depend on what the controller did. Returns `(obs (T, D), mask (T, D))`
  with dropouts, NaN glitches and NaN in every unobserved channel, as the device would see.
  """
  rng = np.random.default_rng(seed)
  amp = 1.0 + 0.1 * rng.standard_normal(4)
  scale = np.abs(synthetic.profiles(np.linspace(0, 1, LENGTH), amp, 0.0)).max(axis=0)
  obs = np.zeros((n_ticks, ctl.n_channels))
  mask = np.zeros((n_ticks, ctl.n_channels), bool)
  ctl.reset()
  command = ctl.last_command
  for t in range(n_ticks):
    phi = (t / (LENGTH - 1)) % 1.0
    base = 0.05 * np.sin(2 * np.pi * phi) - 0.02  # synthetic.profiles' control without offset
    y = synthetic.profiles(phi, amp, float(command[0]) - base)
    y = y + 0.01 * scale * rng.standard_normal(y.shape)
    m = np.array([g == "observed" for g in ctl.groups]) & (rng.random(y.shape) > 0.1)
    y[~np.array([g == "observed" for g in ctl.groups])] = np.nan
    y[rng.random(y.shape) < 0.03] = np.nan
    obs[t], mask[t] = y, m
    command = ctl.step(y, m)
  return obs, mask


def _parity(
  x64: bool, kind: str, n_candidates: int, observe_command: bool = False, settings=_settings
):
  with jax.enable_x64(x64):
    model = _model(x64, kind)
    fc, fp, cfg, mp = settings(model, n_candidates)
    key = jax.random.PRNGKey(3)
    # relock off: the JAX twin has no lock monitor (the observe_command recording loses the
    # phase, which the runtime would answer with its safe command)
    frozen = freeze(model, fc, fp, cfg, mp, key=key, observe_command=observe_command, relock=False)
    ctl = frozen.controller()
    obs, mask = _closed_loop_recording(ctl, 2 * LENGTH)
    ctl.reset()
    commands = np.array([ctl.step(o, m) for o, m in zip(obs, mask)])
    phases = []
    ctl.reset()
    for o, m in zip(obs, mask):
      ctl.step(o, m)
      phases.append(ctl.phase)
    jax_ctl = controllers.mpip(
      model, cfg, mp, fc, fp, controllers.ControllerConfig(observe_command=observe_command)
    )
    _, ref, info = jax.jit(lambda o, m: controllers.run(jax_ctl, key, o, m))(obs, mask)
    return (
      commands,
      np.asarray(ref, np.float64),
      np.array(phases),
      np.asarray(info.phase, np.float64),
      ctl,
    )


@pytest.mark.parametrize("kind, observe_command", [("vonmises", False), ("gaussian", True)])
def test_runtime_equals_jax_mpip_controller_float64(kind, observe_command):
  commands, ref, phases, ref_phases, ctl = _parity(True, kind, 12, observe_command)
  assert ctl.header["mpc"]["random_starts"] == 0  # K <= 2 + E: no random starts
  assert ctl.counters["unobserved_nonfinite"] > 0  # the NaN glitches were exercised
  # 5e-9 rad: the MPC's cost Hessian is ill-conditioned (~5e6), so float64 rounding in a
  # different reduction order shows up near 1e-9. Measured: 3 of 160 commands differed by
  # 1.34e-9 when tests/test_mpc.py had run first in the same process (no shared cache or config
  # is involved; 0 differences above 1e-9 in a fresh process).
  np.testing.assert_allclose(commands, ref, rtol=0, atol=5e-9)
  np.testing.assert_allclose(phases, ref_phases, rtol=0, atol=1e-9)
  assert np.ptp(ref) > 1e-3  # the commands move: the comparison is not vacuous


def test_runtime_equals_jax_mpip_controller_float32():
  commands, ref, phases, ref_phases, _ = _parity(False, "vonmises", 12)
  assert ref.dtype == np.float64 and _model(False).weight_mean.dtype == jnp.float32
  # Relative to the command scale (commands cross zero, so elementwise rtol is meaningless).
  scale = np.abs(ref).max()
  assert np.abs(commands - ref).max() <= 1e-4 * scale
  np.testing.assert_allclose(phases, ref_phases, atol=1e-4)


def _fista_parity(x64: bool):
  """Commands, predicted costs and phases of the runtime and the JAX controller (fast solver)."""
  with jax.enable_x64(x64):
    model = _model(x64)
    fc, fp, cfg, mp = _fista_settings(model)
    key = jax.random.PRNGKey(3)
    ctl = freeze(model, fc, fp, cfg, mp, key=key).controller()
    obs, mask = _closed_loop_recording(ctl, 2 * LENGTH)
    ctl.reset()
    out = [(ctl.step(o, m), ctl.last_cost, ctl.phase) for o, m in zip(obs, mask)]
    jax_ctl = controllers.mpip(model, cfg, mp, fc, fp)
    _, ref, info = jax.jit(lambda o, m: controllers.run(jax_ctl, key, o, m))(obs, mask)
    commands, costs, phases = (np.array(x) for x in zip(*out))
    ref_costs, ref_phases = (np.asarray(x, np.float64) for x in (info.cost, info.phase))
    return commands, np.asarray(ref, np.float64), costs, ref_costs, phases, ref_phases, ctl


def test_fista_runtime_with_mahalanobis_equals_jax_controller_float64_and_float32():
  commands, ref, costs, ref_costs, phases, ref_phases, ctl = _fista_parity(True)
  assert ctl.optimizer == "fista" and ctl.coef_mahalanobis > 0
  # The optimum's cost to rounding at every tick. Its weights too, except along directions in
  # which the cost is flat to 1e-13 (a bound active with a zero multiplier): there the held
  # set of the Newton polish can differ by rounding, and the command by up to 1e-8 (measured:
  # 3 of 160 ticks at 200 iterations, costs equal to 1e-13).
  np.testing.assert_allclose(costs, ref_costs, rtol=1e-11)
  diff = np.abs(commands - ref)
  assert np.mean(diff <= 1e-9) >= 0.95 and diff.max() <= 1e-7, np.sort(diff.ravel())[-5:]
  np.testing.assert_allclose(phases, ref_phases, rtol=0, atol=1e-9)
  assert np.ptp(ref) > 1e-3
  # the Mahalanobis term is in the runtime's cost: without it the commands differ
  plain = _parity(True, "vonmises", 12)[1]
  assert np.abs(plain - ref).max() > 1e-3
  commands, ref, costs, ref_costs, phases, ref_phases, _ = _fista_parity(False)
  assert np.abs(commands - ref).max() <= 1e-4 * np.abs(ref).max()
  np.testing.assert_allclose(costs, ref_costs, rtol=1e-4)
  np.testing.assert_allclose(phases, ref_phases, atol=1e-4)


def test_runtime_equals_mpc_solve_with_random_starts(x64):
  # K > 2 + E: the frozen random starts equal mpc.solve's with the MPC key of freeze.keys.
  model = _model(True)
  fc, fp, cfg, mp = _settings(model, n_candidates=24, iterations=40)
  key = jax.random.PRNGKey(7)
  frozen = freeze(model, fc, fp, cfg, mp, key=key)
  assert frozen.header["mpc"]["random_starts"] == 24 - 2 - 16
  ctl = frozen.controller()
  init_key, mpc_key = keys(key)
  state = enkf.init(model, fc, fp, init_key)
  obs, phase = synthetic.stream(1, seed=9, length=LENGTH)
  mask = np.array([g == "observed" for g in model.layout.groups])

  @jax.jit
  def tick(state, o):
    state, _ = enkf.step(model, fp, state, o, mask, jax.random.PRNGKey(0), method="sqrt")
    return state, mpc.solve(model, state, cfg, mp, mpc_key)

  for o in obs[:40]:
    state, res = tick(state, o)
    command = ctl.step(o, mask)
    ref = np.clip(np.asarray(res.command), ctl.command_lo, ctl.command_hi)
    np.testing.assert_allclose(command, ref, atol=1e-9)
    np.testing.assert_allclose(ctl.ensemble, state.ensemble, atol=1e-9)


# ---- safety -----------------------------------------------------------------------------------


@functools.cache
def _fuzz_controller(gate: float, optimizer: str = "adam"):
  with jax.enable_x64(True):
    model = fit(
      synthetic.cyclic_demos(10, seed=1, mean_length=60),
      FitConfig(basis=BasisConfig("vonmises", 6)),
    )
    settings = _fista_settings if optimizer == "fista" else _settings
    fc, fp, cfg, mp = settings(model, n_candidates=6, iterations=15)
    return freeze(model, fc, fp, cfg, mp, sensor_gate=gate)


_GARBAGE = st.one_of(
  st.floats(allow_nan=True, allow_infinity=True, width=64),
  st.sampled_from([np.nan, np.inf, -np.inf, 1e308, -1e308, 1e30, 0.0, 5e-324]),
  st.floats(-2000.0, 2000.0),
)
_STEPS = 200


@settings(max_examples=50, deadline=None, derandomize=True)
@given(
  obs=hnp.arrays(np.float64, (_STEPS, 4), elements=_GARBAGE),
  mask=hnp.arrays(np.bool_, (_STEPS, 4)),
  dt=st.sampled_from([None, 1.0, 0.0, np.nan, np.inf, 3.0]),
  gate=st.sampled_from([5.0, np.inf]),
  optimizer=st.sampled_from(["adam", "fista"]),
)
def test_fuzz_never_nan_never_out_of_bounds(obs, mask, dt, gate, optimizer):
  # 50 examples x 200 steps = 10,000 steps of random, NaN, inf, huge and missing inputs.
  ctl = _fuzz_controller(gate, optimizer).controller()
  lo, hi = ctl.command_lo, ctl.command_hi
  for o, m in zip(obs, mask):
    command = ctl.step(o, m, dt)
    assert command.shape == (1,)
    assert np.all(np.isfinite(command)), (o, m)
    assert np.all(command >= lo) and np.all(command <= hi)
    assert np.all(np.isfinite(ctl.ensemble))
  c = ctl.counters
  assert c["steps"] == _STEPS
  bad = ~np.isfinite(obs) & mask
  assert c["unobserved_nonfinite"] == int(bad.sum())


def test_fallbacks_are_counted():
  # Huge but finite sensors with the gate off blow the filter up: it resets, never NaNs.
  ctl = _fuzz_controller(np.inf).controller()
  for _ in range(5):
    command = ctl.step(np.full(4, 1e300))
    assert np.all(np.isfinite(command))
  assert ctl.counters["filter_resets"] >= 1
  # The same input with the gate on is ignored instead.
  gated = _fuzz_controller(5.0).controller()
  gated.step(np.full(4, 1e300))
  assert gated.counters["unobserved_gated"] == 4 and gated.counters["filter_resets"] == 0
  # A broken MPC (non-finite cost matrix) falls back to the reactive IP command.
  ctl = _fuzz_controller(5.0).controller()
  ctl.coef_knee = np.nan
  command = ctl.step(np.zeros(4), np.zeros(4, bool))
  assert ctl.counters["mpc_fallbacks"] == 1 and np.all(np.isfinite(command))
  np.testing.assert_allclose(
    command, np.clip(ctl._ip_command(ctl.ensemble), ctl.command_lo, ctl.command_hi)
  )


def test_reset_restores_the_prior():
  ctl = _fuzz_controller(5.0).controller()
  first = [ctl.step(np.full(4, 300.0)) for _ in range(10)]
  ctl.reset()
  np.testing.assert_array_equal(ctl.ensemble, ctl.initial_ensemble)
  again = [ctl.step(np.full(4, 300.0)) for _ in range(10)]
  np.testing.assert_array_equal(np.array(first), np.array(again))
  assert ctl.counters["steps"] == 20  # reset keeps the counters
  ctl.reset_counters()
  assert ctl.counters["steps"] == 0


@pytest.mark.parametrize("used", ["all", "some", "none"])
def test_runtime_update_is_the_serial_update_and_the_exact_kalman_posterior(used):
  """The closed-form update (one Cholesky) against its step-by-step form and against the exact
  Kalman posterior of the augmented linear-Gaussian model that the ensemble represents."""
  with jax.enable_x64(True):
    ctl = freeze(*((m := _model(True)),) + _settings(m)).controller()
  rng = np.random.default_rng(7)
  e, n, d = ctl.n_members, ctl.n_state, ctl.n_channels
  x = ctl.initial_ensemble + 0.3 * rng.standard_normal((e, n)) * ctl.initial_ensemble.std(0)
  x[:, 0] = 0.5 + 0.05 * rng.standard_normal(e)  # no phase wraps: the update is then linear
  y = ctl._observe(x).mean(0) + rng.standard_normal(d)
  mask = {"all": np.ones(d, bool), "some": rng.random(d) < 0.5, "none": np.zeros(d, bool)}[used]
  ctl.ensemble = x.copy()
  ctl._update(y, mask)
  closed = ctl.ensemble
  hx = ctl._observe(x)
  z = np.concatenate([x - x.mean(0), hx - hx.mean(0)], 1)
  ctl._update_serial(z.copy(), x.mean(0), hx.mean(0), y, np.flatnonzero(mask))
  np.testing.assert_allclose(closed, ctl.ensemble, rtol=1e-10, atol=1e-10)
  # Kalman on [state, predictions] with H selecting the used predictions
  prior_mean = np.concatenate([x.mean(0), hx.mean(0)])
  prior_cov = z.T @ z / (e - 1)
  h = np.eye(n + d)[n + np.flatnonzero(mask)]
  s = h @ prior_cov @ h.T + np.diag(ctl.noise[mask])
  gain = prior_cov @ h.T @ np.linalg.inv(s)
  mean = prior_mean + gain @ (y[mask] - h @ prior_mean)
  cov = prior_cov - gain @ h @ prior_cov
  np.testing.assert_allclose(closed.mean(0), mean[:n], rtol=1e-9, atol=1e-9)
  a = closed - closed.mean(0)
  np.testing.assert_allclose(a.T @ a / (e - 1), cov[:n, :n], rtol=1e-8, atol=1e-9)


def test_runtime_vonmises_basis_equals_the_jax_basis():
  """The runtime's von Mises features and Gram (cos/sin products, weights in the exponent)
  against ``mpipjax.basis`` in float64, over wrapping, full and empty intervals."""
  from mpipjax import basis as jbasis

  with jax.enable_x64(True):
    ctl = freeze(*((m := _model(True)),) + _settings(m)).controller()
    ref = jbasis.make_basis(BasisConfig("vonmises", 7), jnp.float64)
    phases = np.linspace(-0.3, 1.4, 23)
    np.testing.assert_allclose(
      ctl.basis.evaluate(phases), np.asarray(ref.evaluate(phases)), rtol=1e-13, atol=1e-15
    )
    np.testing.assert_allclose(
      ctl.basis.evaluate(0.37), np.asarray(ref.evaluate(0.37)), rtol=1e-13, atol=1e-15
    )
    for a, length in [(0.1, 0.25), (0.9, 0.25), (0.0, 1.0), (0.6, 0.0)]:
      np.testing.assert_allclose(
        ctl.basis.horizon_gram(a, length, True),
        np.asarray(ref.horizon_gram(a, length, True)),
        rtol=1e-12,
        atol=1e-15,
      )


def test_step_checks_shapes():
  ctl = _fuzz_controller(5.0).controller()
  with pytest.raises(ValueError, match=r"obs: expected 4 values \(channels \['heel_force'"):
    ctl.step(np.zeros(3))
  with pytest.raises(ValueError, match="mask: expected shape"):
    ctl.step(np.zeros(4), np.ones(3, bool))
  # The full channel vector works too (unobserved channels may hold anything).
  full = np.full(7, np.nan)
  full[:4] = 100.0
  a = ctl.step(full, np.array([1, 1, 1, 1, 0, 0, 0], bool))
  ctl.reset()
  np.testing.assert_array_equal(a, ctl.step(np.full(4, 100.0)))


# ---- file format --------------------------------------------------------------------------


def _saved(tmp_path):
  path = tmp_path / "controller.npz"
  _fuzz_controller(5.0).save(path)
  return path


def _rewrite(path, out, edit_header=None, edit_arrays=None, raw_header=None):
  with np.load(path, allow_pickle=False) as f:
    arrays = {k: f[k] for k in f.files}
  header = json.loads(arrays.pop("header").tobytes())
  if edit_header:
    edit_header(header)
  if edit_arrays:
    edit_arrays(arrays)
  blob = raw_header if raw_header is not None else json.dumps(header).encode()
  np.savez(out, header=np.frombuffer(blob, np.uint8), **arrays)


def test_saved_file_loads_and_behaves_like_the_frozen_one(tmp_path):
  path = _saved(tmp_path)
  with zipfile.ZipFile(path) as z:
    assert all(n.endswith(".npy") for n in z.namelist())
  with np.load(path, allow_pickle=False) as f:  # no object arrays: loads without pickle
    assert all(f[k].dtype != object for k in f.files)
  header, _ = runtime.read(path)
  assert header["format"] == runtime.FORMAT and header["schema_version"] == 1
  assert header["channels"]["names"][:2] == ["heel_force", "toe_force"]
  assert header["channels"]["units"][0] == "N" and header["rates"]["sample_rate"] == 100.0
  assert all(len(s["sha256"]) == 64 for s in header["arrays"].values())
  a, b = DeviceController.load(path), _fuzz_controller(5.0).controller()
  for o in synthetic.stream(1, seed=2, length=60)[0][:30, :4]:
    np.testing.assert_array_equal(a.step(o), b.step(o))


def test_corrupted_files_are_refused_with_the_reason(tmp_path):
  path = _saved(tmp_path)
  raw = bytearray(path.read_bytes())
  # A flipped byte in the array data: the zip CRC or our SHA-256 catches it.
  with np.load(path) as f:
    data = f["initial_ensemble"].tobytes()
  at = bytes(raw).index(data[:64]) + 32
  flipped = bytearray(raw)
  flipped[at] ^= 0x01
  (tmp_path / "flipped.npz").write_bytes(bytes(flipped))
  with pytest.raises(ControllerFileError, match="corrupt|checksum mismatch"):
    DeviceController.load(tmp_path / "flipped.npz")

  # An array changed and the zip rewritten consistently: only the SHA-256 catches it.
  def bump(arrays):
    arrays["command_hi"] = arrays["command_hi"] + 1.0

  _rewrite(path, tmp_path / "bumped.npz", edit_arrays=bump)
  with pytest.raises(ControllerFileError, match="checksum mismatch for array 'command_hi'"):
    DeviceController.load(tmp_path / "bumped.npz")
  # A changed version.
  _rewrite(path, tmp_path / "v2.npz", edit_header=lambda h: h.update(schema_version=2))
  with pytest.raises(ControllerFileError, match="schema version 2, this runtime reads version 1"):
    DeviceController.load(tmp_path / "v2.npz")
  # An edited setting in the header.
  _rewrite(path, tmp_path / "edited.npz", edit_header=lambda h: h["mpc"].update(iterations=1))
  with pytest.raises(ControllerFileError, match="header checksum mismatch"):
    DeviceController.load(tmp_path / "edited.npz")
  # A missing array, a foreign format, a broken header, not a zip at all.
  _rewrite(path, tmp_path / "missing.npz", edit_arrays=lambda a: a.pop("learning_rates"))
  with pytest.raises(ControllerFileError, match="differ from the header"):
    DeviceController.load(tmp_path / "missing.npz")
  _rewrite(path, tmp_path / "foreign.npz", edit_header=lambda h: h.update(format="other"))
  with pytest.raises(ControllerFileError, match="format 'other'"):
    DeviceController.load(tmp_path / "foreign.npz")
  _rewrite(path, tmp_path / "json.npz", raw_header=b"{not json")
  with pytest.raises(ControllerFileError, match="not valid JSON"):
    DeviceController.load(tmp_path / "json.npz")
  # A consistent file (checksums recomputed) with settings this runtime does not implement.
  header, arrays = runtime.read(path)
  header["mpc"]["optimizer"] = "lion"
  runtime.write(tmp_path / "lion.npz", header, arrays)
  with pytest.raises(ControllerFileError, match="inconsistent controller file.*optimizer 'lion'"):
    DeviceController.load(tmp_path / "lion.npz")
  (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 definitely not a controller")
  with pytest.raises(ControllerFileError, match="unreadable or corrupt"):
    DeviceController.load(tmp_path / "junk.npz")


def test_freeze_refuses_what_the_runtime_cannot_reproduce(x64):
  model = _model(True)
  fc, fp, cfg, mp = _settings(model)
  with pytest.raises(ValueError, match="filter_config.update: the device runtime uses"):
    freeze(model, enkf.FilterConfig(update="stochastic"), fp, cfg, mp)
  with pytest.raises(ValueError, match="phase_process_noise: the device runtime's predict"):
    freeze(model, fc, enkf.default_params(model, phase_process_noise=1e-8), cfg, mp)
  with pytest.raises(ValueError, match="optimizer: the runtime implements"):
    freeze(model, fc, fp, mpc.MPCConfig(cost=COST, optimizer="lion"))
  with pytest.raises(ValueError, match="unknown channel .nope.; valid channels"):
    freeze(model, fc, fp, cfg, mp, observed=("heel_force", "nope"))


def test_sgd_optimizer_matches_mpc_solve(x64):
  model = _model(True)
  fc, fp, _, _ = _settings(model)
  cfg = mpc.MPCConfig(cost=COST, n_candidates=6, iterations=25, optimizer="sgd")
  mp = mpc.default_params(model, cfg, WEIGHTS, learning_rate=0.01)
  ctl = freeze(model, fc, fp, cfg, mp).controller()
  state = enkf.init(model, fc, fp, jax.random.split(jax.random.PRNGKey(0))[0])
  o = synthetic.stream(1, seed=3, length=LENGTH)[0][10]
  mask = np.array([g == "observed" for g in model.layout.groups])

  @jax.jit
  def tick(state):
    state, _ = enkf.step(model, fp, state, o, mask, jax.random.PRNGKey(0), method="sqrt")
    return mpc.solve(model, state, cfg, mp, jax.random.PRNGKey(0))

  res = tick(state)
  np.testing.assert_allclose(
    ctl.step(o, mask), np.clip(res.command, ctl.command_lo, ctl.command_hi), atol=1e-9
  )


# ---- no JAX on the device -------------------------------------------------------------------


_DEVICE_SCRIPT = textwrap.dedent("""
    import sys
    sys.modules["jax"] = None  # any "import jax" now raises ImportError
    {import_line}
    import numpy as np
    ctl = DeviceController.load(sys.argv[1])
    rng = np.random.default_rng(0)
    out = [ctl.step(rng.normal(300.0, 100.0, 4))[0] for _ in range(50)]
    assert all(np.isfinite(out))
    assert "jax" not in [m.split(".")[0] for m, v in sys.modules.items() if v is not None]
    print("ok", len(out), ctl.counters["steps"])
""")


@pytest.mark.parametrize("how", ["copied alone", "from the package"])
def test_runtime_runs_with_jax_unimportable(tmp_path, how):
  path = _saved(tmp_path)
  env = dict(os.environ)
  if how == "copied alone":
    device = tmp_path / "device"
    device.mkdir()
    shutil.copy(RUNTIME_FILE, device / "mpip_runtime.py")
    script = _DEVICE_SCRIPT.format(import_line="from mpip_runtime import DeviceController")
    cwd, env["PYTHONPATH"] = device, str(device)
  else:
    script = _DEVICE_SCRIPT.format(
      import_line="from mpipjax.export.runtime import DeviceController"
    )
    cwd = os.path.dirname(os.path.dirname(RUNTIME_FILE))
    env["PYTHONPATH"] = os.path.dirname(cwd)
  out = subprocess.run(
    [sys.executable, "-c", script, str(path)],
    cwd=cwd,
    env=env,
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert out.returncode == 0, out.stderr
  assert out.stdout.strip() == "ok 50 50"


def test_runtime_source_imports_only_numpy_and_the_standard_library():
  import ast

  tree = ast.parse(open(RUNTIME_FILE).read())
  names = set()
  for node in ast.walk(tree):
    if isinstance(node, ast.Import):
      names |= {a.name.split(".")[0] for a in node.names}
    elif isinstance(node, ast.ImportFrom):
      names.add((node.module or "").split(".")[0])
  stdlib = set(sys.stdlib_module_names)
  assert names - stdlib == {"numpy"}, names - stdlib


def test_freeze_refuses_what_the_runtime_does_not_implement(x64):
  model = _model(True)
  fc, fp, cfg, _ = _settings(model)
  mahal = dict(WEIGHTS, control_mahalanobis=0.5)
  ctl = freeze(model, fc, fp, cfg, mpc.default_params(model, cfg, mahal)).controller()
  assert ctl.coef_mahalanobis > 0  # implemented now (parity: test_fista_runtime_...)
  trust = dataclasses.replace(cfg, use_trust_region=True)
  with pytest.raises(ValueError, match="mpc_config.trust_region"):
    freeze(model, fc, fp, trust)
