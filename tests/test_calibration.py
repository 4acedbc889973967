"""MPC calibration: the mpip controller's per-tick log, its closed-loop record, the per-tick
realised vs predicted costs, the walker-clustered regression and the plot."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax import controllers, costs, enkf, mpc, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.data import select_channels
from mpipjax.eval import calibration, closed_loop
from mpipjax.primitives import FitConfig, fit

KNEE = "knee_contact_vertical_r"


def test_regress_recovers_a_known_slope_with_walker_clusters():
  rng = np.random.default_rng(0)
  walkers, ticks, slope, intercept = 12, 300, 0.6, -2.0
  g = np.repeat(np.arange(walkers), ticks)
  x = rng.normal(size=g.size) * 3.0 + rng.normal(size=walkers)[g]
  y = intercept + slope * x + rng.normal(size=walkers)[g] * 0.5 + rng.normal(size=g.size)
  fit_ = calibration.regress(x, y, clusters=g)
  ref_slope, ref_intercept = np.polyfit(x, y, 1)
  np.testing.assert_allclose([fit_.slope, fit_.intercept], [ref_slope, ref_intercept], rtol=1e-10)
  np.testing.assert_allclose(fit_.correlation, np.corrcoef(x, y)[0, 1], rtol=1e-10)
  assert fit_.n == g.size and fit_.n_clusters == walkers
  lo, hi = fit_.slope_ci
  assert lo < slope < hi and hi - lo < 0.2
  assert abs(fit_.slope - slope) < 0.05
  # clustered vs per-tick: one cluster per tick gives the heteroscedasticity-robust error
  per_tick = calibration.regress(x, y)
  assert per_tick.n_clusters == g.size and np.isfinite(per_tick.slope_se)
  # slope 1 when the predicted changes happen
  assert abs(calibration.regress(x, x + rng.normal(size=x.size) * 0.1, g).slope - 1) < 0.01
  one = calibration.regress(x, y, clusters=np.zeros(g.size))
  assert one.n_clusters == 1 and np.isnan(one.slope_se) and np.isnan(one.slope_ci[0])
  with pytest.raises(ValueError, match="at least 3 finite pairs"):
    calibration.regress([1.0, np.nan, 2.0], [1.0, 2.0, 3.0])
  with pytest.raises(ValueError, match="do not vary"):
    calibration.regress(np.ones(5), np.arange(5.0))
  with pytest.raises(ValueError, match="equal lengths"):
    calibration.regress(np.ones(5), np.ones(4))


def _fake_run(every=2, t_len=400, dt=0.01, omega=1.0, horizon=0.25, alive=None):
  """A hand-made run: the channel is 2 + 0.5 sin(t), ticks every `every` steps."""
  n = 2
  t = np.arange(t_len) * dt
  y = 2.0 + 0.5 * np.sin(t)
  values = np.stack([np.stack([y, -y], -1)] * n)  # (n, T, 2)
  tick = np.broadcast_to(np.arange(t_len) // every + 1, (n, t_len)).astype(float)
  full = lambda v: np.full((n, t_len), v, float)
  names = costs.BUILTIN_TERMS
  term_values = np.zeros((n, t_len, len(names)))
  term_values[..., 0] = 3.0
  ref = np.zeros((n, t_len, len(names)))
  ref[..., 0] = 4.0
  log = dict(
    tick=tick,
    cost=full(1.0),
    reference_cost=full(1.5),
    phase=full(0.3),
    phase_velocity=full(omega),
    signal_horizon=full(horizon),
    control_horizon=full(horizon),
    term_values=term_values,
    reference_term_values=ref,
    term_names=names,
  )
  time_alive = np.full(n, t_len * dt) if alive is None else np.asarray(alive, float)
  return types.SimpleNamespace(
    name="mpip", channels=(KNEE, "other"), values=values, dt=dt, time_alive=time_alive, mpc_log=log
  )


def test_tick_log_integrates_the_channel_over_each_ticks_horizon():
  run = _fake_run(alive=[4.0, 2.0])
  log = calibration.tick_log(run, KNEE, skip=0.5)
  # window: H / omega = 0.25 s = 25 samples; ticks every 2 steps from 0.5 s until the window
  # would pass the end (walker 0, 4 s) or the fall (walker 1, 2 s)
  assert np.all(log.window == 25)
  for w, end in ((0, 400), (1, 200)):
    steps = log.step[log.walker == w]
    np.testing.assert_array_equal(steps, np.arange(50, end - 25 + 1, 2))
  y2 = run.values[0, :, 0] ** 2
  k = log.step[0]
  np.testing.assert_allclose(log.realised[0], 0.25 * y2[k : k + 25].mean(), rtol=1e-12)
  np.testing.assert_allclose(log.predicted_change, -1.0)
  np.testing.assert_allclose(log.realised_change, log.realised - 4.0)
  np.testing.assert_allclose(log.time, log.step * 0.01)
  # two channels are summed, as the knee term sums its channels
  both = calibration.tick_log(run, (KNEE, "other"), skip=0.5)
  np.testing.assert_allclose(both.realised, 2 * log.realised, rtol=1e-12)
  increase = calibration.tick_log(run, KNEE, term="knee_force_increase", skip=0.5)
  np.testing.assert_allclose(increase.realised, -log.realised)
  with pytest.raises(ValueError, match="no mpc_log"):
    calibration.tick_log(types.SimpleNamespace(name="passive", mpc_log=None), KNEE)
  with pytest.raises(ValueError, match="unknown channel 'knee'"):
    calibration.tick_log(run, "knee")
  with pytest.raises(ValueError, match="term: expected one of"):
    calibration.tick_log(run, KNEE, term="control_change")


def test_mpip_state_logs_the_chosen_and_the_reference_predictions():
  model = fit(synthetic.cyclic_demos(12, seed=0), FitConfig(basis=BasisConfig("vonmises", 6)))
  cfg = mpc.MPCConfig(n_candidates=4, iterations=20)
  params = mpc.default_params(model, cfg)
  ctrl = controllers.mpip(model, cfg, params)
  obs, _ = synthetic.stream(1, seed=3, offset=0.02)
  mask = np.zeros(obs.shape, bool)
  mask[:, :4] = True
  obs = np.where(mask, obs, np.nan)[:30]

  @jax.jit
  def go(key, o, m):
    def body(s, inp):
      s, c, info = ctrl.step(s, *inp)
      return s, (s.log, info)

    return jax.lax.scan(body, ctrl.init(key), (o, m))

  _, (logs, infos) = go(jax.random.PRNGKey(0), jnp.asarray(obs), jnp.asarray(mask[:30]))
  np.testing.assert_array_equal(logs.tick, np.arange(1, 31))
  np.testing.assert_array_equal(logs.cost, infos.cost)
  np.testing.assert_array_equal(logs.phase, infos.phase)
  coef = np.asarray(params.cost_weights / params.term_scales)
  np.testing.assert_allclose(logs.cost, logs.term_values @ coef, rtol=1e-4, atol=1e-6)
  np.testing.assert_allclose(
    logs.reference_cost, logs.reference_term_values @ coef, rtol=1e-4, atol=1e-6
  )
  # the optimum is no worse than the reference (the posterior mean is a candidate start)
  assert np.all(logs.cost <= logs.reference_cost + 1e-5 * np.abs(logs.reference_cost))
  assert np.all(logs.phase_velocity > 0) and np.allclose(logs.signal_horizon, 0.25)
  vec = jax.vmap(controllers.mpip_log_vector)(logs)
  d = controllers.mpip_log_dict(vec, cfg.cost.term_names)
  np.testing.assert_array_equal(d["term_values"], logs.term_values)
  np.testing.assert_array_equal(d["tick"], logs.tick)
  with pytest.raises(ValueError, match="expected a last axis of"):
    controllers.mpip_log_dict(vec[:, :-1], cfg.cost.term_names)


@pytest.fixture(scope="module")
def short_loop():
  from mpipjax.sim import demos as demos_lib

  demos = demos_lib.simulate(
    demos_lib.SimulateConfig(walkers=2, duration=5.0, threads=2, seed=3, skip_strides=1)
  )
  channels = (
    "heel_force_r",
    "toe_force_r",
    "thigh_angle_r",
    "thigh_angle_l",
    "prosthesis_ankle_angle",
    KNEE,
    "prosthesis_offset",
  )
  model = fit(select_channels(demos, channels), FitConfig(basis=BasisConfig("vonmises", 6)))
  cfg = closed_loop.ClosedLoopConfig(
    walkers=2, duration=3.0, prosthesis_every=2, threads=2, seed=5, skip_strides=1
  )
  walkers = closed_loop.make_walkers(cfg)
  rate = 1.0 / (walkers.control_dt * cfg.prosthesis_every)
  mcfg = mpc.MPCConfig(
    cost=costs.CostConfig(
      knee_channels=(KNEE,), muscle_channels=(), prosthesis_ankle=None, control="prosthesis_offset"
    ),
    n_candidates=4,
    iterations=20,
  )
  params = mpc.default_params(model, mcfg, {"knee_force_reduction": 1.0, "control_change": 0.1})
  ctrl = controllers.mpip(
    model,
    mcfg,
    params,
    enkf.FilterConfig(update="sqrt"),
    enkf.default_params(model, initial_phase_std=0.25, phase_process_noise=1e-9),
    controllers.ControllerConfig(control_rate=rate),
  )
  run = closed_loop.run("mpip", ctrl, walkers, cfg, model=model, latent=(KNEE,), progress=False)
  return model, cfg, run


def test_short_closed_loop_records_finite_mpc_logs_of_the_right_shape(short_loop, tmp_path):
  model, cfg, run = short_loop
  n, t_len = run.values.shape[:2]
  log = run.mpc_log
  assert log is not None and log["term_names"] == costs.BUILTIN_TERMS
  for k in ("tick", "cost", "reference_cost", "phase", "phase_velocity", "signal_horizon"):
    assert log[k].shape == (n, t_len), k
    assert np.all(np.isfinite(log[k])), k
  assert log["term_values"].shape == (n, t_len, len(costs.BUILTIN_TERMS))
  assert np.all(np.isfinite(log["term_values"])) and np.all(
    np.isfinite(log["reference_term_values"])
  )
  # one tick every prosthesis_every steps, the record held in between
  alive = int(min(run.time_alive.min() / run.dt, t_len))
  np.testing.assert_array_equal(
    log["tick"][:, :alive], np.broadcast_to(np.arange(alive) // 2 + 1, (n, alive))
  )
  # the forecasts before the log are still parsed: the same phase velocity, per sample vs per s
  np.testing.assert_allclose(
    run.forecast_phase_velocity[:, :alive] * model.layout.sample_rate,
    log["phase_velocity"][:, :alive],
    rtol=1e-5,
  )
  assert run.forecasts[KNEE].shape == (n, t_len, len(closed_loop.FORECAST_AHEAD))
  ticks = calibration.tick_log(run, KNEE, skip=0.5)
  assert ticks.walker.size > 50 and set(np.unique(ticks.walker)) <= set(range(n))
  for f in ("predicted", "reference", "realised", "predicted_change", "realised_change"):
    assert np.all(np.isfinite(getattr(ticks, f))), f
  assert np.all(ticks.realised >= 0) and np.all(ticks.reference > 0)
  fit_ = calibration.regress(ticks)
  assert np.isfinite(fit_.slope) and fit_.n == ticks.walker.size
  print(
    f"short loop: n={fit_.n} slope={fit_.slope:.3g} CI={fit_.slope_ci} r={fit_.correlation:.3g} "
    f"mean predicted change {ticks.predicted_change.mean():.4g}, "
    f"realised / reference {ticks.realised.mean() / ticks.reference.mean():.3g}"
  )
  path = calibration.plot(ticks, tmp_path / "calibration.png")
  with open(path, "rb") as f:
    assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_mpip_walks_a_batch_of_trust_radii_and_mahalanobis_weights_in_one_program():
  model = fit(synthetic.cyclic_demos(12, seed=0), FitConfig(basis=BasisConfig("vonmises", 6)))
  cfg = mpc.MPCConfig(n_candidates=4, iterations=20, use_trust_region=True)
  i = cfg.cost.term_names.index(costs.CONTROL_MAHALANOBIS)
  base = mpc.default_params(model, cfg, trust_region=0.0)
  settings = [
    base,
    base._replace(trust_region=jnp.asarray(0.5, base.trust_region.dtype)),
    base._replace(cost_weights=base.cost_weights.at[i].set(10.0)),
  ]
  ctrl = controllers.mpip(model, cfg, base)
  obs, _ = synthetic.stream(1, seed=3, offset=0.02)
  mask = np.zeros(obs.shape, bool)
  mask[:, :4] = True
  obs, mask = jnp.asarray(np.where(mask, obs, np.nan)[:40]), jnp.asarray(mask[:40])

  def walk(state):
    def body(s, inp):
      s, c, _ = ctrl.step(s, *inp)
      return s, (c, s.log.cost)

    return jax.lax.scan(body, state, (obs, mask))[1]

  batch = jax.jit(jax.vmap(walk))
  keys = jnp.stack([jax.random.PRNGKey(1)] * 3)
  stacked = jax.tree.map(lambda *x: jnp.stack(x), *settings)
  state = controllers.with_mpc_params(jax.vmap(ctrl.init)(keys), stacked)
  cmds, cost = (np.asarray(a) for a in batch(state))
  assert np.all(np.isfinite(cmds)) and np.all(np.isfinite(cost))
  assert np.max(np.abs(cmds[1] - cmds[0])) > 1e-4 and np.max(np.abs(cmds[2] - cmds[0])) > 1e-4
  batch(controllers.with_mpc_params(state, jax.tree.map(lambda x: x[::-1], stacked)))
  assert batch._cache_size() == 1
