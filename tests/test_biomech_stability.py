"""Rosenstein maximum Lyapunov exponent: nolds, chaotic maps and flows, limit cycles, jit/vmap."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax.biomech import metrics as mt
from mpipjax.biomech import stability as st


@functools.cache
def _logistic(n=3000, x0=0.1234):
  x = np.empty(n)
  x[0] = x0
  for i in range(1, n):
    x[i] = 4.0 * x[i - 1] * (1.0 - x[i - 1])
  return x


def _rk4(f, v, dt, n):
  out = np.empty((n, len(v)))
  for i in range(n):
    out[i] = v
    k1 = f(v)
    k2 = f(v + dt / 2 * k1)
    k3 = f(v + dt / 2 * k2)
    k4 = f(v + dt * k3)
    v = v + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
  return out


@functools.cache
def _lorenz(n, dt):
  def f(v):
    return np.array([10.0 * (v[1] - v[0]), v[0] * (28.0 - v[2]) - v[1], v[0] * v[1] - 8 / 3 * v[2]])

  return _rk4(f, np.array([1.0, 1.0, 1.0]), dt, n + 1000)[1000:]


def _upcrossing_strides(x, n_strides):
  up = np.where((x[:-1] < 0) & (x[1:] >= 0))[0] + 1
  k = min(len(up), n_strides + 1)
  hs = np.zeros(n_strides + 1, int)
  hs[:k] = up[:k]
  return mt.windows_from_heel_strikes(jnp.asarray(hs), k)


def _config(**kw):
  return st.LyapunovConfig(**{"samples_per_stride": 1, **kw})


# jitted once per config: one compilation instead of a hundred eager primitives
_max_lyapunov = jax.jit(st.max_lyapunov, static_argnames=("config",))
_stride_lyapunov = jax.jit(st.stride_lyapunov, static_argnames=("config",))


# ------------------------------------------------------------------------------------------
# against nolds.lyap_r (1-D series)


@pytest.mark.parametrize(
  "emb_dim,lag,min_tsep,traj", [(1, 1, 10, 10), (3, 2, 20, 15), (5, 3, 50, 51)]
)
def test_matches_nolds_lyap_r(x64, emb_dim, lag, min_tsep, traj):
  nolds = pytest.importorskip("nolds")
  x = _logistic()[:1200] + 0.3 * np.sin(np.arange(1200) / 7.0)  # aperiodic, with a slow component
  ref = nolds.lyap_r(
    x, emb_dim=emb_dim, lag=lag, min_tsep=min_tsep, trajectory_len=traj, fit="poly"
  )
  # z-scoring a 1-D series scales all distances (same slope); chunking changes only the blocking
  variants = ((None, False), (128, True)) if emb_dim == 5 else ((None, False),)
  for chunk, standardize in variants:
    cfg = _config(
      emb_dim=emb_dim,
      lag=lag,
      min_tsep=min_tsep,
      trajectory_len=traj,
      fit_range=(0, traj - 1),
      chunk_size=chunk,
      standardize=standardize,
    )
    res = _max_lyapunov(x, config=cfg)
    assert bool(res.ok)
    # float64 both sides, the same neighbours: only summation order differs
    np.testing.assert_allclose(float(res.exponent), ref, rtol=1e-9, atol=1e-12)
  np.testing.assert_array_equal(
    st.delay_embed(x, emb_dim, lag), nolds.measures.delay_embedding(x, emb_dim, lag)
  )


def test_matches_nolds_in_float32():
  nolds = pytest.importorskip("nolds")
  x = _lorenz(1500, 0.02)[:, 0]
  ref = nolds.lyap_r(x, emb_dim=3, lag=5, min_tsep=50, trajectory_len=40, fit="poly")
  res = _max_lyapunov(
    jnp.asarray(x, jnp.float32),
    config=_config(emb_dim=3, lag=5, min_tsep=50, trajectory_len=40, fit_range=(0, 39)),
  )
  # float32 Gram distances can swap near-tied neighbours of a few points; the mean slope moves
  # by far less than 1%.
  np.testing.assert_allclose(float(res.exponent), ref, rtol=1e-2)


def test_padding_beyond_n_valid_equals_the_truncated_series(x64):
  nolds = pytest.importorskip("nolds")
  x = _logistic()[:900]
  cfg = _config(emb_dim=2, lag=1, min_tsep=20, trajectory_len=12, fit_range=(0, 11))
  padded = np.concatenate([x, np.full(300, 7.0)])  # junk after n_valid must not matter
  res = _max_lyapunov(padded, config=cfg, n_valid=900)
  ref = nolds.lyap_r(x, emb_dim=2, lag=1, min_tsep=20, trajectory_len=12, fit="poly")
  np.testing.assert_allclose(float(res.exponent), ref, rtol=1e-9)
  assert int(res.n_reference) == 900 - 1 - 12 + 1
  too_few = _max_lyapunov(padded, config=cfg, n_valid=50)
  assert not bool(too_few.ok)
  with pytest.raises(ValueError, match="at least"):
    st.max_lyapunov(x[:40], cfg)  # fewer than cfg.min_points() = 54


# ------------------------------------------------------------------------------------------
# known exponents


def test_logistic_map_exponent_is_ln2(x64):
  # r = 4: lambda = ln 2 per iteration. 1-D map, so m = 1; 3000 points put nearest neighbours
  # ~1e-4 apart, and the divergence stays exponential for ~8 iterations before saturating.
  res = _max_lyapunov(_logistic(), config=_config(min_tsep=10, trajectory_len=8, fit_range=(0, 5)))
  np.testing.assert_allclose(float(res.exponent), np.log(2.0), rtol=0.02)


def test_lorenz_exponent(x64):
  # sigma=10, rho=28, beta=8/3: lambda ~ 0.906 per time unit. Full 3-D state, 5000 samples at
  # dt = 0.02. The first ~0.5 time units are Rosenstein's alignment transient (steeper) and the
  # curve saturates after ~3, so the slope is fitted over 0.5-2.5 time units. Finite data make
  # Rosenstein's estimate a little low (here ~0.82); 15% covers that, while a wrong distance,
  # time step or scaling would be off by far more.
  dt = 0.02
  cfg = _config(
    min_tsep=50, trajectory_len=126, fit_range=(25, 125), chunk_size=1000, standardize=False
  )
  res = _max_lyapunov(_lorenz(5000, dt), config=cfg)
  assert bool(res.ok)
  np.testing.assert_allclose(float(res.exponent) / dt, 0.906, rtol=0.15)


def test_decaying_transverse_perturbation_of_a_limit_cycle_gives_exactly_minus_gamma(x64):
  # x, y on the unit circle (100 samples a cycle, exact), z = exp(-gamma t): the nearest neighbour
  # of a point is the same phase one cycle later, their distance is z (1 - e^{-gamma T}) and
  # shrinks at rate gamma, so the exponent is -gamma T per stride: negative, as for any
  # attracting limit cycle.
  n, strides = 100, 40
  i = np.arange(n * strides + 1)
  gamma_t = 0.05  # per stride
  state = np.stack(
    [np.cos(2 * np.pi * i / n), np.sin(2 * np.pi * i / n), np.exp(-gamma_t * i / n)], 1
  )
  s = mt.windows_from_heel_strikes(jnp.arange(0, n * strides + 1, n), strides + 1)
  res = _stride_lyapunov(state, s, config=st.LyapunovConfig())
  assert bool(res.ok)
  np.testing.assert_allclose(float(res.exponent), -gamma_t, rtol=1e-6)


@functools.cache
def _van_der_pol_and_rossler():
  mu = 0.2
  vdp = _rk4(
    lambda v: np.array([v[1], mu * (1 - v[0] ** 2) * v[1] - v[0]]),
    np.array([0.5, 0.0]),
    2 * np.pi / 150,
    150 * 65,
  )
  a, b, c = 0.2, 0.2, 5.7
  ros = _rk4(
    lambda v: np.array([-v[1] - v[2], v[0] + a * v[1], b + v[2] * (v[0] - c)]),
    np.array([1.0, 1.0, 0.0]),
    6.07 / 150,
    150 * 70,
  )[150 * 5 :]
  return vdp, ros


def test_limit_cycle_is_near_zero_and_chaos_positive_through_the_stride_pipeline(x64):
  # 60 strides (upward zero crossings), resampled to 100 samples, neighbours > 50 samples apart,
  # fit over 0-50 samples, per stride. A Van der Pol limit cycle: the only divergence is the
  # neighbour-selection bias over the first samples (~0.1 / stride); Rossler (chaotic, ~0.07 per
  # time unit, ~6 time units a cycle; its short-term exponent is larger) must come out clearly
  # positive.
  vdp, ros = _van_der_pol_and_rossler()
  lam = {}
  for name, x in (("vdp", vdp), ("ros", ros)):
    s = _upcrossing_strides(x[:, 0], 60)
    assert int(np.sum(s.valid)) == 60
    res = _stride_lyapunov(x, s, config=st.LyapunovConfig())
    assert bool(res.ok)
    lam[name] = float(res.exponent)
  assert abs(lam["vdp"]) < 0.35
  assert lam["ros"] > 0.5
  assert lam["ros"] > 3 * abs(lam["vdp"])


# ------------------------------------------------------------------------------------------
# resampling, stride selection, jit / vmap / chunking


def test_resample_strides_is_exact_for_linear_signals(x64):
  x = np.stack([np.arange(500.0), 3.0 - 2 * np.arange(500.0)], 1)
  s = mt.StrideWindows(
    jnp.array([10, 117, 0]), jnp.array([117, 240, 0]), jnp.array([True, True, False])
  )
  rs = np.asarray(st.resample_strides(x, s, 100))
  assert rs.shape == (3, 100, 2)
  k = np.arange(100) / 100
  np.testing.assert_allclose(rs[0, :, 0], 10 + 107 * k, rtol=1e-12)
  np.testing.assert_allclose(rs[1, :, 1], 3 - 2 * (117 + 123 * k), rtol=1e-12)
  np.testing.assert_array_equal(rs[2], 0.0)
  series, n_valid = st.concatenate_strides(rs, jnp.array([False, True, True]) & s.valid)
  assert int(n_valid) == 100
  np.testing.assert_allclose(series[:100], rs[1])


def test_n_strides_uses_the_first_valid_strides(x64):
  _, ros = _van_der_pol_and_rossler()
  s = _upcrossing_strides(ros[:, 0], 60)
  cfg = st.LyapunovConfig()
  short = _stride_lyapunov(ros, s, config=cfg, n_strides=30)
  cut = s._replace(valid=s.valid & (jnp.arange(60) < 30))
  np.testing.assert_allclose(
    float(short.exponent), float(_stride_lyapunov(ros, cut, config=cfg).exponent), rtol=1e-12
  )
  full = float(_stride_lyapunov(ros, s, config=cfg).exponent)
  assert float(short.exponent) != pytest.approx(full)  # the count did matter


def test_jit_nojit_and_vmap_over_walkers():
  # (chunked == full is checked against nolds in float64 above)
  rng = np.random.default_rng(0)
  n_walkers, n_strides, length = 3, 12, 110
  t = np.arange(n_strides * length + 20)
  base = np.stack([np.sin(2 * np.pi * t / length), np.cos(2 * np.pi * t / length)], 1)
  states = np.stack(
    [base + 0.05 * np.cumsum(rng.normal(size=base.shape), 0) / 10 for _ in range(n_walkers)]
  ).astype(np.float32)
  strides = [
    mt.windows_from_heel_strikes(jnp.arange(n_strides + 1) * length + w, n_strides + 1 - w)
    for w in range(n_walkers)
  ]  # different stride counts per walker
  cfg = st.LyapunovConfig(emb_dim=2, lag=10)
  f = lambda x, s: st.stride_lyapunov(x, s, cfg)
  loop = [f(jnp.asarray(states[w]), strides[w]) for w in range(n_walkers)]  # eager, no jit
  jf = jax.jit(f)
  jitted = jf(states[0], strides[0])
  np.testing.assert_allclose(jitted.exponent, loop[0].exponent, rtol=1e-4)
  # float32: eager and fused kernels round differently and may pick another of two near-tied
  # neighbours for a few points, which moves single divergence samples by ~1e-4 (relative)
  np.testing.assert_allclose(jitted.divergence, loop[0].divergence, rtol=1e-3)
  stack = lambda trees: jax.tree.map(lambda *a: jnp.stack(a), *trees)
  batched = jax.jit(jax.vmap(f))(jnp.asarray(states), stack(strides))
  np.testing.assert_allclose(batched.exponent, [r.exponent for r in loop], rtol=1e-4)
  np.testing.assert_array_equal(batched.n_reference, [int(r.n_reference) for r in loop])
  assert len(set(np.asarray(batched.n_reference).tolist())) == n_walkers  # the counts did differ
  n = jf._cache_size()
  jf(states[0] * 2.0, strides[1])
  assert jf._cache_size() == n


def test_config_validation():
  with pytest.raises(ValueError, match="fit_range"):
    st.LyapunovConfig(trajectory_len=51, fit_range=(0, 51))
  with pytest.raises(ValueError, match="emb_dim"):
    st.LyapunovConfig(emb_dim=0)
  with pytest.raises(ValueError, match="chunk_size"):
    st.LyapunovConfig(chunk_size=0)
