"""EnBIP filter: exact-Kalman references, masks, NaNs, jit/vmap, gradients."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax import enkf, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.primitives import FitConfig, fit

OBSERVED = [0, 1, 2, 3]  # heel, toe, thigh, ankle; knee and muscle are latent, 6 is control
KNEE = 4


@functools.cache
def _model(x64: bool, n_demos=30):
  with jax.enable_x64(x64):
    return fit(synthetic.cyclic_demos(n_demos, seed=0), FitConfig(basis=BasisConfig("vonmises", 8)))


def _fixed_phase_state(model, weights, phase=0.37):
  e = weights.shape[0]
  ens = jnp.concatenate([jnp.full((e, 1), phase), jnp.zeros((e, 1)), weights], axis=1)
  return enkf.FilterState(ens, weights)


def _dense_conditional(model, mu, sigma, phase, y, observed, r):
  """Exact Gaussian conditional of the weights given y_obs = H w + v (float64, dense)."""
  feats = np.asarray(model.basis(phase))
  nb, d = model.layout.n_basis, model.layout.n_channels
  h = np.zeros((len(observed), d * nb))
  for i, c in enumerate(observed):
    h[i, c * nb : (c + 1) * nb] = feats
  s = h @ sigma @ h.T + np.diag(r[observed])
  k = sigma @ h.T @ np.linalg.inv(s)
  return mu + k @ (y[observed] - h @ mu), sigma - k @ h @ sigma


def test_sqrt_update_is_exact_kalman_at_any_ensemble_size(x64):
  model = _model(True)
  params = enkf.default_params(model)
  rng = np.random.default_rng(0)
  y = np.asarray(synthetic.profiles(0.37, np.ones(4), 0.02))
  mask = np.zeros(7, bool)
  mask[OBSERVED] = True
  for e in (5, 40):
    w = (
      model.weight_mean
      + rng.normal(size=(e, model.weight_mean.shape[0]))
      @ np.linalg.cholesky(np.asarray(model.weight_cov)).T
    )
    state = _fixed_phase_state(model, jnp.asarray(w))
    post = enkf.update(model, params, state, y, mask, method="sqrt")
    mu, sigma = np.mean(w, 0), np.cov(w, rowvar=False)
    m_ref, c_ref = _dense_conditional(
      model, mu, sigma, 0.37, y, OBSERVED, np.asarray(params.observation_noise)
    )
    m, c = enkf.weight_posterior(post)
    scale = np.sqrt(np.diag(sigma)).max()
    np.testing.assert_allclose(m, m_ref, atol=1e-8 * scale)
    np.testing.assert_allclose(c, c_ref, atol=1e-8 * scale**2)
    np.testing.assert_allclose(post.phase, 0.37)  # no phase spread: phase untouched


def test_sqrt_update_equals_the_serial_square_root_steps(x64):
  """The closed form (one Cholesky factor) is the serial filter's own square root, member by
  member, not only its mean and covariance: a NumPy loop over the used channels as reference,
  with the phase spread (so the predictions are nonlinear in the state) and a partial mask."""
  model = _model(True)
  params = enkf.default_params(model)
  rng = np.random.default_rng(4)
  e = 12
  w = model.weight_mean + 0.5 * rng.normal(size=(e, model.weight_mean.shape[0])) * np.sqrt(
    np.diag(np.asarray(model.weight_cov))
  )
  ens = np.concatenate([0.4 + 0.03 * rng.normal(size=(e, 1)), np.ones((e, 1)), w], axis=1)
  y = np.asarray(synthetic.profiles(0.41, np.ones(4), 0.02))
  mask = np.array([True, False, True, True, False, True, False])
  post = enkf.update(
    model, params, enkf.FilterState(jnp.asarray(ens), jnp.asarray(w)), y, mask, method="sqrt"
  )
  hx = np.asarray(enkf.observe(model, jnp.asarray(ens)))
  r = np.asarray(params.noise_scale * params.observation_noise)
  z = np.concatenate([ens - ens.mean(0), hx - hx.mean(0)], 1)
  zbar = np.concatenate([ens.mean(0), hx.mean(0)])
  n = ens.shape[1]
  for d in np.flatnonzero(mask):
    hd = z[:, n + d].copy()
    s = hd @ hd / (e - 1) + r[d]
    k = hd @ z / ((e - 1) * s)
    zbar = zbar + k * (y[d] - zbar[n + d])
    z = z - np.outer(hd / (1 + np.sqrt(r[d] / s)), k)
  np.testing.assert_allclose(np.asarray(post.ensemble), zbar[:n] + z[:, :n], rtol=1e-9, atol=1e-12)


def test_stochastic_update_converges_to_exact_conditional(x64):
  model = _model(True)
  params = enkf.default_params(model)
  y = np.asarray(synthetic.profiles(0.37, np.ones(4) * 1.05, 0.02))
  mask = np.zeros(7, bool)
  mask[OBSERVED] = True
  mu, sigma = np.asarray(model.weight_mean), np.asarray(model.weight_cov)
  m_ref, c_ref = _dense_conditional(
    model, mu, sigma, 0.37, y, OBSERVED, np.asarray(params.observation_noise)
  )
  sd = np.sqrt(np.diag(sigma))
  errors = []
  for i, e in enumerate((100, 1000, 20000)):
    cfg = enkf.FilterConfig(ensemble_size=e, init="prior")
    state = enkf.init(model, cfg, params, jax.random.PRNGKey(i))
    state = _fixed_phase_state(model, state.weights)
    post = enkf.update(model, params, state, y, mask, jax.random.PRNGKey(10 + i))
    m, c = enkf.weight_posterior(post)
    errors.append((np.abs((m - m_ref) / sd).max(), np.abs(c - c_ref).max() / np.abs(c_ref).max()))
  mean_err, cov_err = zip(*errors)
  assert mean_err[2] < mean_err[0] and cov_err[2] < cov_err[0]
  assert mean_err[2] < 0.05 and cov_err[2] < 0.05, errors


def test_more_of_the_cycle_observed_means_better_phase_and_latent_forecast():
  model = _model(False)
  params = enkf.default_params(model, initial_phase_mean=0.0, initial_phase_std=0.05)
  obs, true_phase = synthetic.stream(2, seed=3, length=100, offset=0.03)
  start = 15  # the walk starts at phase ~0.15; the filter believes 0 +- 0.05
  obs, true_phase = obs[start:], true_phase[start:]
  mask = np.zeros(obs.shape, bool)
  mask[:, OBSERVED] = True
  state0 = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
  run = jax.jit(lambda o, m: enkf.filter(model, params, state0, o, m, method="sqrt"))
  ahead = jnp.linspace(0.0, 0.2, 11)
  horizon = 80  # one compiled program: samples after the first n are unobserved (NaN)
  phase_err, latent_err = [], []
  fractions = (0.05, 0.2, 0.4, 0.75)
  for f in fractions:
    n = int(f * 100)
    o = np.where(np.arange(horizon)[:, None] < n, obs[:horizon], np.nan)
    state, diag = run(jnp.asarray(o), jnp.asarray(mask[:horizon]))
    err = (float(diag.phase_mean[-1]) - true_phase[horizon - 1] + 0.5) % 1 - 0.5
    phase_err.append(abs(err))
    mean, _ = enkf.forecast(model, state, ahead)
    future = obs[horizon - 1 + (ahead * 99).round().astype(int), KNEE]
    latent_err.append(float(np.sqrt(np.mean((np.asarray(mean[:, KNEE]) - future) ** 2))))
  print(
    "observed fraction",
    fractions,
    "phase error",
    np.round(phase_err, 4),
    "knee forecast RMSE (N)",
    np.round(latent_err, 1),
  )
  assert phase_err[-1] < 0.5 * phase_err[0] and phase_err[2] < phase_err[0]
  assert latent_err[-1] < 0.5 * latent_err[0] and latent_err[2] < latent_err[0]


@pytest.mark.parametrize("method", ["stochastic", "sqrt"])
def test_mask_equals_nan_and_ignores_value(method):
  model = _model(False)
  params = enkf.default_params(model)
  state = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
  state = enkf.predict(model, params, state, jax.random.PRNGKey(1), 20.0)
  y = jnp.asarray(synthetic.profiles(0.2, np.ones(4), 0.0))
  key = jax.random.PRNGKey(2)
  mask = jnp.array([1, 1, 0, 1, 0, 0, 0], bool)
  a = enkf.update(model, params, state, y, mask, key, method)
  b = enkf.update(model, params, state, y.at[2].set(1e6), mask, key, method)
  c = enkf.update(model, params, state, y.at[2].set(jnp.nan), mask.at[2].set(True), key, method)
  np.testing.assert_array_equal(a.ensemble, b.ensemble)
  np.testing.assert_allclose(a.ensemble, c.ensemble, rtol=1e-6, atol=1e-6)
  # Observing the masked channel does change the state.
  d = enkf.update(model, params, state, y, mask.at[2].set(True), key, method)
  assert not np.allclose(a.ensemble, d.ensemble)


def test_masking_a_channel_equals_deleting_it(x64):
  demos = synthetic.cyclic_demos(30, seed=0)
  cfg = FitConfig(basis=BasisConfig("vonmises", 8))
  full = fit(demos, cfg)
  keep = [n for n in demos.schema.names if n != "thigh_angle"]
  reduced = fit(demos.select(keep), cfg)
  obs, _ = synthetic.stream(1, seed=5)
  obs = obs[:40]
  mask = np.zeros(obs.shape, bool)
  mask[:, OBSERVED] = True
  mask[:, 2] = False  # thigh masked in the full model ...
  params_f, params_r = enkf.default_params(full), enkf.default_params(reduced)
  sf = enkf.init(full, enkf.FilterConfig(), params_f, jax.random.PRNGKey(0))
  sr = enkf.init(reduced, enkf.FilterConfig(), params_r, jax.random.PRNGKey(0))
  key = jax.random.PRNGKey(1)
  out_f, _ = enkf.filter(full, params_f, sf, obs, mask, key, method="sqrt")
  cols = [i for i in range(7) if i != 2]
  out_r, _ = enkf.filter(reduced, params_r, sr, obs[:, cols], mask[:, cols], key, method="sqrt")
  # ... equals the model that never had it (shared phase, velocity and weights).
  nb = full.layout.n_basis
  keep_cols = [0, 1] + [2 + c * nb + b for c in cols for b in range(nb)]
  np.testing.assert_allclose(out_f.ensemble[:, keep_cols], out_r.ensemble, rtol=1e-9, atol=1e-9)


def test_sensor_dropout_mid_sequence_stays_finite_and_degrades_gracefully():
  model = _model(False)
  params = enkf.default_params(model)
  obs, _ = synthetic.stream(2, seed=7, offset=0.02)
  obs = obs[:150]
  base = np.zeros(obs.shape, bool)
  base[:, OBSERVED] = True
  dropped = base.copy()
  dropped[75:, 0] = False  # heel sensor fails mid-stride ...
  corrupt = obs.copy()
  corrupt[75:, 0] = np.nan  # ... and reads NaN from then on
  state0 = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
  run = jax.jit(lambda o, m: enkf.filter(model, params, state0, o, m, jax.random.PRNGKey(1)))
  ahead = jnp.linspace(0, 0.3, 16)
  future = synthetic.stream(3, seed=7, offset=0.02)[0][149 + (ahead * 99).astype(int), KNEE]

  def knee_rmse(o, m):
    s, _ = run(jnp.asarray(o), jnp.asarray(m))
    assert np.all(np.isfinite(s.ensemble))
    mean, var = enkf.forecast(model, s, ahead)
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(var))
    return float(np.sqrt(np.mean((np.asarray(mean[:, KNEE]) - future) ** 2)))

  full = knee_rmse(obs, base)
  drop = knee_rmse(corrupt, base)  # NaN treated as missing
  none = knee_rmse(obs, np.zeros_like(base))  # nothing observed at all
  print(f"knee forecast RMSE: all sensors {full:.1f} N, heel lost {drop:.1f} N, none {none:.1f} N")
  assert drop <= 3.0 * full + 20.0
  assert drop < none


def test_jit_equals_no_jit_and_vmap_equals_loop():
  model = _model(False)
  params = enkf.default_params(model)
  obs, _ = synthetic.stream(1, seed=2)
  obs = jnp.asarray(obs[:10])
  mask = jnp.ones(obs.shape, bool).at[:, 4:].set(False)
  state0 = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))

  def run(key, scale):
    p = params._replace(noise_scale=scale)
    return enkf.filter(model, p, state0, obs, mask, key)[0].ensemble

  keys = jax.random.split(jax.random.PRNGKey(3), 8)
  scales = jnp.linspace(0.5, 2.0, 8)
  with jax.disable_jit():
    eager = run(keys[0], scales[0])
  jitted = jax.jit(run)(keys[0], scales[0])
  np.testing.assert_allclose(eager, jitted, rtol=1e-4, atol=1e-4)
  batched = jax.jit(jax.vmap(run))(keys, scales)
  looped = jnp.stack([jax.jit(run)(k, s) for k, s in zip(keys, scales)])
  np.testing.assert_allclose(batched, looped, rtol=1e-4, atol=1e-4)


def test_no_recompile_when_mask_or_noise_change():
  model = _model(False)
  traces = []

  @jax.jit
  def step(params, state, y, mask, key):
    traces.append(1)
    return enkf.step(model, params, state, y, mask, key)

  params = enkf.default_params(model)
  state = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
  y = jnp.asarray(synthetic.profiles(0.01, np.ones(4), 0.0))
  key = jax.random.PRNGKey(1)
  step(params, state, y, jnp.ones(7, bool), key)
  step(
    params._replace(
      noise_scale=jnp.asarray(3.0, params.noise_scale.dtype),
      observation_noise=params.observation_noise * 2,
    ),
    state,
    y,
    jnp.zeros(7, bool).at[0].set(True),
    key,
  )
  step(params, state, y.at[3].set(jnp.nan), jnp.ones(7, bool), key)
  assert len(traces) == 1


@pytest.mark.parametrize("method", ["stochastic", "sqrt"])
def test_grad_of_forecast_loss_wrt_noise_scale_matches_finite_differences(x64, method):
  model = _model(True)
  obs, _ = synthetic.stream(1, seed=4, offset=0.02)
  obs = jnp.asarray(obs[5:20])
  mask = jnp.zeros(obs.shape, bool).at[:, :4].set(True)
  params = enkf.default_params(model)
  state0 = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
  target = jnp.asarray(synthetic.stream(1, seed=4, offset=0.02)[0][40:60, KNEE])

  def loss(log_scale):
    p = params._replace(noise_scale=jnp.exp(log_scale))
    s, _ = enkf.filter(model, p, state0, obs, mask, jax.random.PRNGKey(1), method=method)
    mean, _ = enkf.forecast(model, s, jnp.linspace(0.2, 0.39, 20))
    return jnp.mean((mean[:, KNEE] - target) ** 2)

  g = jax.grad(loss)(0.3)
  h = 1e-5
  fd = (loss(0.3 + h) - loss(0.3 - h)) / (2 * h)
  assert np.isfinite(g) and abs(g) > 0
  np.testing.assert_allclose(g, fd, rtol=1e-4)


def test_cyclic_wrap_pulls_toward_prior_member(x64):
  model = _model(True)
  params = enkf.default_params(model, wrap_pull=0.25)
  state = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
  moved = state.weights + 1.0
  ens = (
    state.ensemble.at[:, 2:]
    .set(moved)
    .at[:, 0]
    .set(jnp.linspace(0.9, 0.999, state.ensemble.shape[0]))
    .at[:, 1]
    .set(0.0101)
  )
  state = enkf.FilterState(ens, state.prior_weights)
  out = enkf.predict(
    model, params._replace(phase_process_noise=jnp.asarray(0.0)), state, jax.random.PRNGKey(1), 1.0
  )
  wrapped = np.asarray(ens[:, 0] + 0.0101 >= 1.0)
  assert wrapped.any() and (~wrapped).any()
  np.testing.assert_allclose(out.weights[wrapped], moved[wrapped] - 0.25, atol=1e-12)
  np.testing.assert_allclose(out.weights[~wrapped], moved[~wrapped], atol=1e-12)
  assert np.all((out.phase >= 0) & (out.phase < 1))


def test_process_noise_matches_white_noise_acceleration_covariance(x64):
  model = _model(True)
  q, dt = 1e-6, 3.0
  params = enkf.default_params(model, phase_process_noise=q)
  e = 20000
  ens = jnp.zeros((e, 2 + model.weight_mean.shape[0])).at[:, 0].set(0.2)
  out = enkf.predict(model, params, enkf.FilterState(ens, ens[:, 2:]), jax.random.PRNGKey(0), dt)
  cov = np.cov(np.stack([out.phase - 0.2, out.phase_velocity]))
  ref = q * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
  np.testing.assert_allclose(cov, ref, rtol=0.05)


def test_bad_inputs():
  model = _model(False)
  params = enkf.default_params(model)
  state = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
  with pytest.raises(ValueError, match=r"obs: expected shape \(7,\)"):
    enkf.update(model, params, state, jnp.zeros(6), None, jax.random.PRNGKey(0))
  with pytest.raises(ValueError, match="mask: expected shape"):
    enkf.update(model, params, state, jnp.zeros(7), jnp.ones(3, bool), jax.random.PRNGKey(0))
  with pytest.raises(ValueError, match="observations: expected shape"):
    enkf.filter(model, params, state, jnp.zeros((5, 3)))
  with pytest.raises(ValueError, match="key"):
    enkf.update(model, params, state, jnp.zeros(7), None, None, "stochastic")
  with pytest.raises(ValueError, match="method"):
    enkf.update(model, params, state, jnp.zeros(7), None, None, "unscented")
  with pytest.raises(ValueError, match="ensemble_size"):
    enkf.ensemble_size(model, enkf.FilterConfig(ensemble_size=5))
  with pytest.raises(ValueError, match="unknown filter param"):
    enkf.default_params(model, noise=1.0)
  with pytest.raises(ValueError, match="update"):
    enkf.FilterConfig(update="ekf")


# ---- beyond the paper's setup: given ensembles, sequences of different lengths, no control ----


def _stream(model, n=3, t_steps=70, seed=1):
  obs, _ = synthetic.stream(2, seed=seed, length=40)
  obs = jnp.asarray(obs[:t_steps], model.weight_mean.dtype)
  mask = jnp.zeros(obs.shape, bool).at[:, OBSERVED].set(True)
  return obs, mask


def test_from_ensemble_rebuilds_a_state_and_names_bad_members():
  model = _model(False)
  params = enkf.default_params(model, initial_phase_std=0.2)
  s0 = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
  again = enkf.from_ensemble(model, s0.phase, s0.phase_velocity, s0.weights, s0.prior_weights)
  np.testing.assert_array_equal(again.ensemble, s0.ensemble)
  np.testing.assert_array_equal(again.prior_weights, s0.prior_weights)
  # a filter started from the given members runs as from init
  obs, mask = _stream(model)
  a, _ = enkf.filter(model, params, s0, obs, mask)
  b, _ = enkf.filter(model, params, again, obs, mask)
  np.testing.assert_array_equal(a.ensemble, b.ensemble)
  shifted = enkf.from_ensemble(model, s0.phase + 1.25, s0.phase_velocity, s0.weights)
  np.testing.assert_allclose(shifted.phase, np.mod(np.asarray(s0.phase) + 1.25, 1.0), atol=1e-6)
  w = s0.weights
  with pytest.raises(ValueError, match=r"weights: expected shape \(E >= 2, "):
    enkf.from_ensemble(model, s0.phase[:1], s0.phase_velocity[:1], w[:1])
  with pytest.raises(ValueError, match=r"phase_velocity: expected shape \(30,\)"):
    enkf.from_ensemble(model, s0.phase, s0.phase_velocity[:3], w)
  with pytest.raises(ValueError, match="weights: expected finite values"):
    enkf.from_ensemble(model, s0.phase, s0.phase_velocity, w.at[0, 0].set(jnp.nan))
  with pytest.raises(ValueError, match="prior_weights: expected shape"):
    enkf.from_ensemble(model, s0.phase, s0.phase_velocity, w, w[:, :3])


def test_sequences_of_different_lengths_filter_as_each_alone(x64):
  model = _model(True)  # float64: vmapped and single programs round alike
  params = enkf.default_params(model, initial_phase_std=0.1)
  obs, mask = _stream(model)
  t_steps, lengths = obs.shape[0], [70, 33, 0]
  keys = jax.random.split(jax.random.PRNGKey(3), 3)
  states = jax.vmap(lambda k: enkf.init(model, enkf.FilterConfig(), params, k))(keys)
  batch_obs = jnp.stack([obs, obs[::-1], obs])
  batch_mask = jnp.stack([mask] * 3)
  run = jax.jit(
    lambda s, o, m, n, k: enkf.filter_sequences(model, params, s, o, m, n, k, dt_steps=1.0)
  )
  final, diag = run(states, batch_obs, batch_mask, np.array(lengths), keys)
  assert diag.phase_mean.shape == (3, t_steps)
  for i, n in enumerate(lengths):
    s_i = jax.tree.map(lambda x: x[i], states)
    alone, d_alone = enkf.filter(model, params, s_i, batch_obs[i, :n], batch_mask[i, :n], keys[i])
    if n == 0:
      alone = s_i
    # the state after its own length, held over the padding
    np.testing.assert_allclose(final.ensemble[i], alone.ensemble, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(diag.active[i], np.arange(t_steps) < n)
    assert not np.asarray(diag.used_mask[i, n:]).any()
    if n:
      np.testing.assert_allclose(diag.phase_mean[i, :n], d_alone.phase_mean, atol=1e-9)
    # past the length the diagnostics describe the held state
    held_phase, _ = enkf.phase_stats(model, alone)
    np.testing.assert_allclose(diag.phase_mean[i, n:], held_phase, atol=1e-9)
  # other lengths: the same program
  run(states, batch_obs, batch_mask, np.array([5, 6, 7]), keys)
  assert run._cache_size() == 1
  # jit == no-jit
  eager, _ = enkf.filter_sequences(
    model, params, states, batch_obs, batch_mask, np.array(lengths), keys
  )
  np.testing.assert_allclose(eager.ensemble, final.ensemble, rtol=1e-9, atol=1e-9)
  with pytest.raises(ValueError, match=r"lengths: expected \(3,\) integers in \[0, 70\]"):
    enkf.filter_sequences(model, params, states, batch_obs, batch_mask, [70, 71, 0], keys)
  with pytest.raises(ValueError, match=r"length: expected an integer in \[0, 70\]"):
    enkf.filter(model, params, jax.tree.map(lambda x: x[0], states), obs, mask, length=2.5)


def test_an_ip_without_a_control_channel_predicts():
  from mpipjax import controllers

  demos = synthetic.cyclic_demos(12, seed=0)
  keep = [n for n, g in zip(demos.schema.names, demos.schema.groups) if g != "control"]
  model = fit(demos.select(keep), FitConfig(basis=BasisConfig("vonmises", 6)))
  assert "control" not in model.layout.groups
  params = enkf.default_params(model)
  s0 = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
  obs = jnp.asarray(demos.select(keep).trajectories[0], jnp.float32)
  mask = jnp.zeros(obs.shape, bool).at[:, OBSERVED].set(True)
  state, diag = enkf.filter(model, params, s0, obs, mask)
  assert np.isfinite(np.asarray(diag.phase_mean)).all()
  assert abs(float(diag.phase_mean[-1]) - 1.0) % 1.0 < 0.1  # tracked to the stride's end
  mean, var = enkf.forecast(model, state, jnp.asarray([0.1, 0.2]))
  assert mean.shape == (2, len(keep)) and np.isfinite(np.asarray(mean)).all()
  with pytest.raises(ValueError, match="model: this IP has no control channel"):
    controllers.reactive_ip(model, enkf.FilterConfig(), params)
