"""The device runtime's lock monitor: it finds the phase from any start, notices a lost lock
(innovations, phase velocity, time gaps, outages), sends the safe command while unlocked and
re-locks by itself; a hypothesis fuzz of the runtime with the contract's input kinds."""

import functools
import os

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mpipjax import cli, config, enkf, mpc, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.bench import relock as bench_relock
from mpipjax.export import freeze
from mpipjax.primitives import FitConfig, fit

LENGTH = 100  # ticks per stride of bench_relock's walk
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@functools.cache
def _frozen(observe_command: bool = False, relock: bool = True):
  with jax.enable_x64(True):
    model = fit(synthetic.cyclic_demos(12, seed=0), FitConfig(basis=BasisConfig("vonmises", 8)))
    cfg = mpc.MPCConfig(n_candidates=4, iterations=10)
    return freeze(
      model,
      enkf.FilterConfig(update="sqrt"),
      enkf.default_params(model, phase_process_noise=0.0, initial_phase_std=0.25),
      cfg,
      mpc.default_params(model, cfg, {"knee_force_reduction": 1.0, "control_change": 0.1}),
      observe_command=observe_command,
      relock=relock,
    )


def _ctl(**kw):
  return _frozen(**kw).controller()


@pytest.mark.parametrize("start", [0.0, 0.3, 0.6, 0.7, 0.9])
def test_finds_the_phase_from_any_start(start):
  r = bench_relock.run_case(_ctl(), "start", start, stretch_ticks=0)
  assert r["relocked"] and r["relock_ticks"] <= 2 * LENGTH, r
  assert r["safe_command_while_unlocked"] and r["finite_and_in_bounds"]


@pytest.mark.parametrize(
  "kind, observe_command",
  [
    ("stuck", False),
    ("gate_edge", False),
    ("dt_glitch", False),
    ("time_gap", False),
    ("outage", False),
  ],
)
def test_relocks_within_two_strides_after_a_bad_stretch(kind, observe_command):
  ctl = _ctl(observe_command=observe_command)
  r = bench_relock.run_case(ctl, kind, 0.4, stretch_ticks=400)
  assert r["relocked"], r
  assert r["safe_command_while_unlocked"] and r["finite_and_in_bounds"]
  c = r["counters"]
  assert c["lock_lost"] >= 1 and c["relocked"] >= 1 and c["relock_searches"] >= 1
  if kind == "time_gap":
    assert c["time_gaps"] == 1
  if kind == "dt_glitch":
    assert c["dt_invalid"] > 0


def test_observe_command_relocks_after_an_outage():
  # fed its own commands this small model's filter runs ~0.02 cycles behind even on a clean
  # walk, so the bound here is looser than the benchmark's 0.02
  r = bench_relock.run_case(_ctl(observe_command=True), "outage", 0.4, stretch_ticks=400)
  assert r["counters"]["relocked"] >= 1 and r["final_phase_error"] < 0.05, r
  assert r["safe_command_while_unlocked"] and r["finite_and_in_bounds"]


def test_unlocked_command_is_the_safe_command_and_diagnostics_say_why():
  ctl = _ctl()
  obs, _ = bench_relock.walk(ctl.n_channels, 3 * LENGTH, 0.2)
  sensors = obs[:, ctl.observed_index]
  for t in range(2 * LENGTH):
    ctl.step(sensors[t])
  d = ctl.diagnostics()
  assert d["locked"] and d["reason"] == "" and d["innovation"] < ctl.innovation_threshold
  assert set(d) == {
    "locked",
    "reason",
    "innovation",
    "phase",
    "phase_spread",
    "phase_velocity",
    "counters",
  }
  # a one-tick gap of three strides: the phase is unknown
  command = ctl.step(sensors[2 * LENGTH], None, 3.0 * LENGTH)
  d = ctl.diagnostics()
  assert not d["locked"] and d["reason"] == "time gap" and d["counters"]["time_gaps"] == 1
  np.testing.assert_array_equal(command, ctl.safe_command)
  # the safe command: the IP prior's mean control over the stride, within the bounds
  grid = np.linspace(0, 1, 64, endpoint=False)
  mean = (ctl.mean_control_weights @ ctl.basis.evaluate(grid).T).mean(axis=1)
  np.testing.assert_allclose(ctl.safe_command, np.clip(mean, ctl.command_lo, ctl.command_hi))
  assert ctl.counters["unlocked_ticks"] == 1


def test_a_long_outage_unlocks_and_observe_command_does_not_feed_it():
  ctl = _ctl(observe_command=True)
  obs, _ = bench_relock.walk(ctl.n_channels, LENGTH, 0.0)
  for t in range(LENGTH // 2):
    ctl.step(obs[t, ctl.observed_index])
  before = ctl.ensemble.copy()
  ctl.step(np.zeros(len(ctl.observed)), np.zeros(len(ctl.observed), bool))
  # no sensor value: the last command is not fed back (the filter only predicts)
  moved = before.copy()
  moved[:, 0] = np.mod(before[:, 0] + before[:, 1] * ctl.dt_steps, 1.0)
  np.testing.assert_allclose(ctl.ensemble[:, 0], moved[:, 0])
  for _ in range(int(1.2 * LENGTH)):
    ctl.step(np.zeros(len(ctl.observed)), np.zeros(len(ctl.observed), bool))
  assert not ctl.locked and ctl.lock_reason == "outage"


def test_relock_off_is_the_plain_filter():
  on, off = _ctl(), _ctl(relock=False)
  assert on.relock and not off.relock
  obs, _ = bench_relock.walk(on.n_channels, LENGTH, 0.0)
  for o in obs[:, on.observed_index]:  # a clean walk from phase 0: the monitor never acts
    np.testing.assert_array_equal(on.step(o), off.step(o))
  assert on.counters["lock_lost"] == 0


def test_export_refuses_an_initial_phase_std_that_cannot_find_the_phase():
  with jax.enable_x64(True):
    model = fit(synthetic.cyclic_demos(8, seed=0), FitConfig(basis=BasisConfig("vonmises", 5)))
  cfg = config.load(None, ["filter.initial_phase_std=0", "filter.update=sqrt"])
  with pytest.raises(ValueError, match="filter.initial_phase_std: 0 cannot find the phase"):
    cli.build_controller(cfg, model)
  # the shipped device and tiny configs lock from any start
  for name in ("device", "tiny"):
    c = config.load(os.path.join(ROOT, "configs", f"{name}.toml"))
    assert c.filter.initial_phase_std >= cli.MIN_INITIAL_PHASE_STD and c.export.relock


_VALUE = st.one_of(
  st.floats(allow_nan=True, allow_infinity=True, width=64),
  st.sampled_from([np.nan, np.inf, -np.inf, 1e308, -1e308, 0.0, 5e-324]),
  st.floats(-2000.0, 2000.0),
  st.integers(-(10**6), 10**6),
)
_DT = st.one_of(
  st.none(),
  st.sampled_from([0.0, -1.0, np.nan, np.inf, 1e9, 3.0, 0.5]),
  st.floats(allow_nan=True, allow_infinity=True),
  st.integers(-5, 500),
)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(
  ticks=st.lists(
    st.tuples(
      st.lists(_VALUE, min_size=4, max_size=4), st.lists(st.booleans(), min_size=4, max_size=4), _DT
    ),
    min_size=40,
    max_size=40,
  ),
  observe_command=st.booleans(),
)
def test_fuzz_with_relock_never_nan_never_out_of_bounds(ticks, observe_command):
  # 25 x 40 = 1,000 ticks here (the benchmark: 10,000 per scenario): lists of ints and floats,
  # masks as lists of bools, dt of every kind.
  ctl = _ctl(observe_command=observe_command)
  for values, mask, dt in ticks:
    command = ctl.step(values, mask, dt)
    assert np.all(np.isfinite(command))
    assert np.all(command >= ctl.command_lo) and np.all(command <= ctl.command_hi)
    assert np.all(np.isfinite(ctl.ensemble))
    d = ctl.diagnostics()
    if not d["locked"]:
      np.testing.assert_array_equal(command, ctl.safe_command)
  assert ctl.counters["steps"] == len(ticks)


@pytest.mark.parametrize("kind", ["outage", "dt_glitch"])
def test_device_export_observing_its_command_relocks_within_two_strides(kind):
  # the two benchmark cases that failed (213 / 223 ticks) while the command was observed again
  # right after the re-lock: the MPC's commands pulled the re-seeded members' phase off
  ctl = bench_relock.make_export("device", observe_command=True).controller()
  assert abs(ctl.command_settle - LENGTH) <= 5  # one stride of ticks (from the prior velocity)
  r = bench_relock.run_case(ctl, kind, 0.303, stretch_ticks=5000)
  assert r["relocked"] and r["relock_ticks"] <= 2 * LENGTH, r
  assert r["safe_command_while_unlocked"] and r["finite_and_in_bounds"]
