"""The MJX closed-loop engine (float64 MJX physics + reflex walker + a filter controller, one
jitted program per chunk) against the plain-MuJoCo engine the walker was tuned on."""

import numpy as np
import pytest

from mpipjax import controllers, enkf
from mpipjax.basis import BasisConfig
from mpipjax.data import select_channels
from mpipjax.eval import closed_loop
from mpipjax.primitives import FitConfig, fit
from mpipjax.sim import demos as demos_lib

LATENT = ("knee_contact_vertical_r", "knee_contact_vertical_l")


@pytest.fixture(scope="module")
def runs():
  demos = demos_lib.simulate(demos_lib.SimulateConfig(walkers=2, duration=8.0, threads=2, seed=3))
  channels = (
    (
      "heel_force_r",
      "toe_force_r",
      "heel_force_l",
      "toe_force_l",
      "thigh_angle_r",
      "thigh_angle_l",
      "prosthesis_ankle_angle",
    )
    + LATENT
    + ("prosthesis_offset",)
  )
  model = fit(select_channels(demos, channels), FitConfig(basis=BasisConfig("vonmises", 8)))
  out = {"model": model}
  for engine in ("mujoco", "mjx"):
    cfg = closed_loop.ClosedLoopConfig(
      walkers=2,
      duration=4.0,
      prosthesis_every=2,
      threads=2,
      seed=5,
      engine=engine,
      chunk_seconds=2.0,
      skip_strides=1,
    )
    walkers = closed_loop.make_walkers(cfg)
    rate = 1.0 / (walkers.control_dt * cfg.prosthesis_every)
    ctrl = controllers.reactive_ip(
      model,
      enkf.FilterConfig(update="sqrt"),
      enkf.default_params(model, initial_phase_std=0.25, phase_process_noise=1e-9),
      controllers.ControllerConfig(control=("prosthesis_offset",), control_rate=rate),
    )
    out[engine] = closed_loop.run(
      "reactive_ip", ctrl, walkers, cfg, model=model, latent=LATENT, progress=False
    )
    out["parts"] = (ctrl, walkers, cfg)
  return out


def test_mjx_engine_walks_like_the_mujoco_engine(runs):
  a, b = runs["mujoco"], runs["mjx"]
  assert a.channels == b.channels and a.values.shape == b.values.shape
  assert not a.fell.any() and not b.fell.any()
  assert np.isfinite(b.values).all()
  np.testing.assert_array_equal(b.time_alive, 4.0)
  # Both engines count the same strides (+-1 per walker over 4 s).
  assert np.all(np.abs(a.strides.valid.sum(1) - b.strides.valid.sum(1)) <= 1)
  assert b.strides.valid.sum() >= 2
  names = list(a.channels)
  for ch in ("knee_reaction_vertical_r", "knee_contact_vertical_l", "thigh_angle_r"):
    i = names.index(ch)
    ma, mb = a.values[:, 50:, i].mean(), b.values[:, 50:, i].mean()
    sd = a.values[:, 50:, i].std()
    assert abs(ma - mb) < 0.1 * sd + 0.02 * abs(ma), (ch, ma, mb)
  # The engine ran as jitted chunks (2 of 2 s), the first one with the compilation.
  assert len(b.chunk_s) == 2 and a.chunk_s == ()


def test_mjx_engine_records_commands_and_forecasts(runs):
  b = runs["mjx"]
  names = list(b.channels)
  np.testing.assert_array_equal(b.commands, b.values[:, :, names.index("prosthesis_offset")])
  assert np.ptp(b.commands) > 0  # the reactive IP moves the offset
  assert set(b.forecasts) == set(LATENT)
  for f in b.forecasts.values():
    assert f.shape == b.values.shape[:2] + (len(closed_loop.FORECAST_AHEAD),)
    assert np.isfinite(f[:, 100:]).all()
  nrmse = closed_loop.forecast_nrmse(b)
  for ch in LATENT:
    assert all(v is not None and 0 < v < 3 for v in nrmse[ch].values()), nrmse


def test_mjx_engine_is_built_once_per_population_and_repeats_its_walk(runs):
  # A comparison's controllers share one population and its engine: the MJX model and compiled
  # chunk are built once, and the next run of the same controller repeats the walk exactly.
  ctrl, walkers, cfg = runs["parts"]
  from mpipjax.sim import engines

  built = lambda: [e for e in walkers.engines.values() if isinstance(e, engines.MjxEngine)]
  (engine,) = built()
  programs = dict(engine._programs)
  again = closed_loop.run(
    "reactive_ip", ctrl, walkers, cfg, model=runs["model"], latent=LATENT, progress=False
  )
  assert built() == [engine] and engine._programs == programs
  # another population (here: two copies of it) builds its own
  assert closed_loop.tile_walkers(walkers, 2).engines == {}
  np.testing.assert_array_equal(again.values, runs["mjx"].values)
  np.testing.assert_array_equal(again.commands, runs["mjx"].commands)


def test_bad_engine():
  with pytest.raises(ValueError, match="engine"):
    closed_loop.ClosedLoopConfig(engine="warp")
  with pytest.raises(ValueError, match="chunk_seconds"):
    closed_loop.ClosedLoopConfig(chunk_seconds=0)
