"""The fused online filter step (``enkf.online``): the same ensemble as ``enkf.step`` with the
same keys, for both updates, one compiled program per filter (no recompiles over a stream)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax import enkf, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.primitives import FitConfig, fit


@functools.cache
def _model():
  with jax.enable_x64(True):
    return fit(synthetic.cyclic_demos(12, seed=0), FitConfig(basis=BasisConfig("vonmises", 6)))


def _stream():
  """30 observations of a synthetic walk with unobserved channels, a dropout and a glitch."""
  obs, _ = synthetic.stream(1, seed=4)
  obs = obs[:30]
  mask = np.ones(obs.shape, bool)
  mask[:, 4:] = False  # latent channels and the control unobserved
  mask[7, 1] = False  # a dropout
  obs[11, 0] = np.nan  # a glitch: unobserved too
  return obs, mask


@pytest.mark.parametrize("method", ["stochastic", "sqrt"])
def test_online_step_equals_step_with_the_same_keys_and_compiles_once(x64, method):
  model = _model()
  params = enkf.default_params(model)
  config = enkf.FilterConfig(update=method)
  obs, mask = _stream()
  f = enkf.online(model, config, params, jax.random.PRNGKey(0), dt_steps=2.0)
  # the reference: enkf.step from the same initial state with the keys the online step splits
  k_init, key = jax.random.split(jax.random.PRNGKey(0))
  state = enkf.init(model, config, params, k_init)
  np.testing.assert_array_equal(f.ensemble, state.ensemble)
  ref_step = jax.jit(
    lambda s, o, m, k: enkf.step(model, params, s, o, m, k, method=method, dt_steps=2.0)
  )
  e, k = jnp.array(f.ensemble), f.key
  for t in range(len(obs)):
    key, k_step = jax.random.split(key)
    state, diag = ref_step(state, obs[t], mask[t], k_step)
    e, k, phase = f.step(e, k, jnp.asarray(obs[t]), jnp.asarray(mask[t]))
    np.testing.assert_allclose(e, state.ensemble, rtol=0, atol=1e-12)
    np.testing.assert_allclose(phase, diag.phase_mean, atol=1e-12)
    np.testing.assert_array_equal(k, key)
  assert np.ptp(np.asarray(e)[:, 0]) > 0 and np.all(np.isfinite(e))
  assert f.step._cache_size() == 1  # every call of the stream ran one compiled program


def test_online_rejects_bad_dt_and_bad_shapes():
  model = _model()
  with jax.enable_x64(True):
    params = enkf.default_params(model)
    with pytest.raises(ValueError, match="dt_steps"):
      enkf.online(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0), dt_steps=-1.0)
    f = enkf.online(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0), donate=False)
    d = model.layout.n_channels
    with pytest.raises(ValueError, match="obs: expected shape"):
      f.step(f.ensemble, f.key, jnp.zeros(d + 1), jnp.ones(d + 1, bool))


@pytest.mark.parametrize("method", ["stochastic", "sqrt"])
def test_online_stream_draws_ahead_the_online_steps_draws(x64, method):
  # enkf.online_stream: the same stream as enkf.online (same keys and draws, made 8 steps
  # ahead in one program), across block boundaries; one compiled program each
  model = _model()
  params = enkf.default_params(model)
  config = enkf.FilterConfig(update=method)
  obs, mask = _stream()
  f = enkf.online(model, config, params, jax.random.PRNGKey(1), dt_steps=2.0, donate=False)
  s = enkf.online_stream(model, config, params, jax.random.PRNGKey(1), dt_steps=2.0, block=8)
  np.testing.assert_array_equal(s.ensemble, f.ensemble)
  e, k = f.ensemble, f.key
  for t in range(len(obs)):
    e, k, phase = f.step(e, k, jnp.asarray(obs[t]), jnp.asarray(mask[t]))
    got = s.step(jnp.asarray(obs[t]), jnp.asarray(mask[t]))
    np.testing.assert_allclose(s.ensemble, e, rtol=1e-13, atol=1e-12)  # rounding
    np.testing.assert_allclose(got, phase, atol=1e-12)
  # the stream's key is that of the step after its last block: 4 blocks drawn for 30 steps
  for _ in range(2):
    k, _ = jax.random.split(k)
  np.testing.assert_array_equal(s.key, k)
  assert s._step._cache_size() == 1 and s._draws._cache_size() == 1


def test_online_stream_draws_in_the_dtypes_of_step(x64):
  # a float32 model with float64 params: the ensemble is float64, the update's perturbations
  # are drawn in the model's dtype (as enkf.update draws them)
  with jax.enable_x64(False):
    model = fit(synthetic.cyclic_demos(12, seed=0), FitConfig(basis=BasisConfig("vonmises", 6)))
  params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), enkf.default_params(model))
  config = enkf.FilterConfig(update="stochastic")
  obs, _ = synthetic.stream(1, seed=4)
  mask = np.ones(obs.shape, bool)
  mask[:, 4:] = False
  f = enkf.online(model, config, params, jax.random.PRNGKey(2), donate=False)
  s = enkf.online_stream(model, config, params, jax.random.PRNGKey(2), block=4)
  assert model.weight_mean.dtype == np.float32 and f.ensemble.dtype == np.float64
  e, k = f.ensemble, f.key
  for t in range(6):
    e, k, _ = f.step(e, k, jnp.asarray(obs[t]), jnp.asarray(mask[t]))
    s.step(jnp.asarray(obs[t]), jnp.asarray(mask[t]))
    np.testing.assert_allclose(s.ensemble, e, rtol=1e-9, atol=1e-6)


def test_online_stream_rejects_a_bad_block_and_bad_shapes():
  model = _model()
  with jax.enable_x64(True):
    params = enkf.default_params(model)
    for block in (0, 2.5, True):
      with pytest.raises(ValueError, match="block"):
        enkf.online_stream(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0), block=block)
      with pytest.raises(ValueError, match="block"):
        enkf.OnlineStream(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0), block=block)
    state = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="noise: expected shape"):
      enkf.predict(model, params, state, None, noise=jnp.zeros(3))
    s = enkf.online_stream(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
    d = model.layout.n_channels
    with pytest.raises(ValueError, match="obs: expected shape"):
      s.step(jnp.zeros(d + 1), jnp.ones(d + 1, bool))
