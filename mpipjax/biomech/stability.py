"""Local dynamic stability: Rosenstein's maximum Lyapunov exponent of a gait state, in JAX.

Procedure (Rosenstein, Collins & De Luca 1993; the gait convention of Dingwell & Cusumano 2000 and
Bruijn et al. 2013):

1. Each stride ``[start, stop]`` of a ``(T, D)`` multivariate state is linearly resampled to
   ``n = samples_per_stride`` samples (``start + (stop - start) k / n``, ``k = 0..n-1``; the closing
   heel strike is the next stride's first sample) and the strides are concatenated: ``N = S n``.
2. Optional z-scoring of every variable (over the used samples), then a delay embedding with
   dimension ``m`` and lag ``L``: ``X_i = [x_i, x_{i+L}, ..., x_{i+(m-1)L}]`` (``m = 1``: the state
   itself), ``M = N - (m - 1) L`` points of dimension ``D m``.
3. Reference points ``i < n_traj = M - K + 1`` (``K = trajectory_len``). The nearest neighbour
   ``j(i) = argmin_j ||X_i - X_j||_2`` over ``j < n_traj`` with ``|i - j| > min_tsep`` (default half
   a stride, 50 samples): neighbours on different strides, not the same one.
4. Mean log divergence ``y(k) = mean_i ln ||X_{i+k} - X_{j(i)+k}||_2``, ``k = 0..K-1`` (pairs at
   distance exactly 0 are left out).
5. Least-squares slope of ``y(k)`` over ``k in [fit_range]`` (default 0..50: the first half
   stride), in ln-units per sample; the exponent is reported **per stride**: ``slope × n``
   (unit: 1/stride, i.e. the e-fold divergence rate per gait cycle).

Steps 3-5 follow ``nolds.lyap_r`` exactly (Euclidean distance, the ``|i - j| <= min_tsep``
exclusion, neighbours only among the first ``n_traj`` points, zero distances dropped, polyfit over
``k``); with ``samples_per_stride=1`` the exponent equals its ``lyap_r(..., fit="poly")``.

Distances come from the Gram expansion ``|a|^2 + |b|^2 - 2 a.b`` of the centred points; the full
``M × M`` matrix by default (6000 points: 144 MB in float32), or ``chunk_size`` rows at a time
(``lax.map``) to bound memory. Everything has fixed shapes, so results vmap over walkers; under
``vmap`` the full matrix exists once per walker, so batch with ``chunk_size`` (e.g. 500: 12 MB a
walker for 6000 points).

A reasonable gait state from :mod:`mpipjax.sim.sensors` is :data:`GAIT_STATE_CHANNELS` (thigh
angles and velocities, prosthesis ankle angle and velocity, pelvis height and forward velocity),
z-scored (``standardize=True``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mpipjax.biomech.metrics import StrideWindows

__all__ = [
  "GAIT_STATE_CHANNELS",
  "LyapunovConfig",
  "LyapunovResult",
  "resample_strides",
  "concatenate_strides",
  "delay_embed",
  "max_lyapunov",
  "stride_lyapunov",
]


#: A multivariate gait state (sensor channel names) for the exponent; 8 dimensions.
GAIT_STATE_CHANNELS = (
  "thigh_angle_r",
  "thigh_angle_l",
  "thigh_velocity_r",
  "thigh_velocity_l",
  "prosthesis_ankle_angle",
  "prosthesis_ankle_velocity",
  "pelvis_z",
  "pelvis_vx",
)


@dataclasses.dataclass(frozen=True)
class LyapunovConfig:
  """Static settings of the exponent (changing one recompiles).

  Attributes:
    samples_per_stride: resampled samples per stride ``n``; the exponent is ``slope × n`` (per
      stride). Use 1 to get the slope per sample of a raw series.
    emb_dim: delay-embedding dimension ``m`` (1: no embedding).
    lag: embedding lag ``L`` in samples.
    min_tsep: neighbours must be **more than** this many samples apart (default: half a stride).
    trajectory_len: samples ``K`` the divergence is followed (``k = 0..K-1``).
    fit_range: inclusive ``(first, last)`` ``k`` of the line fit (default: 0..0.5 stride).
    standardize: z-score each variable over the used samples first (units of a multivariate
      state differ; a single series' exponent does not change, the slope is scale-free).
    chunk_size: reference rows per block of the distance matrix; ``None``: the whole matrix.
  """

  samples_per_stride: int = 100
  emb_dim: int = 1
  lag: int = 1
  min_tsep: int = 50
  trajectory_len: int = 51
  fit_range: tuple[int, int] = (0, 50)
  standardize: bool = True
  chunk_size: int | None = None

  def __post_init__(self):
    for name in ("samples_per_stride", "emb_dim", "lag", "trajectory_len"):
      v = getattr(self, name)
      if not isinstance(v, int) or v < 1:
        raise ValueError(f"LyapunovConfig.{name}: expected a positive int, got {v!r}")
    if not isinstance(self.min_tsep, int) or self.min_tsep < 0:
      raise ValueError(f"LyapunovConfig.min_tsep: expected an int >= 0, got {self.min_tsep!r}")
    a, b = self.fit_range
    if not (0 <= a < b < self.trajectory_len):
      raise ValueError(
        f"LyapunovConfig.fit_range: expected 0 <= first < last < trajectory_len="
        f"{self.trajectory_len}, got {self.fit_range!r}"
      )
    if self.chunk_size is not None and not (
      isinstance(self.chunk_size, int) and self.chunk_size >= 1
    ):
      raise ValueError(
        f"LyapunovConfig.chunk_size: expected None or a positive int, got {self.chunk_size!r}"
      )

  def min_points(self) -> int:
    """Fewest series samples for which every reference point has a neighbour (as nolds)."""
    return (self.emb_dim - 1) * self.lag + self.trajectory_len - 1 + 2 * self.min_tsep + 2


class LyapunovResult(NamedTuple):
  """Result of :func:`max_lyapunov`.

  Attributes:
    exponent: maximum Lyapunov exponent per stride (``slope × samples_per_stride``; 1/stride).
    slope: the fitted slope per sample (ln-units / sample).
    divergence: Float[Array, "K"], mean log divergence ``y(k)`` (ln of the state's units).
    n_reference: reference points that had a neighbour.
    ok: False when there were too few samples (some reference point had no neighbour) or fewer
      than two finite fit points; the exponent is then not meaningful.
  """

  exponent: jnp.ndarray
  slope: jnp.ndarray
  divergence: jnp.ndarray
  n_reference: jnp.ndarray
  ok: jnp.ndarray


def _as_state(x) -> jnp.ndarray:
  x = jnp.asarray(x)
  if x.ndim == 1:
    x = x[:, None]
  if x.ndim != 2:
    raise ValueError(f"state: expected a (T,) or (T, D) array, got shape {x.shape}")
  if not jnp.issubdtype(x.dtype, jnp.floating):
    x = x.astype(jnp.result_type(float))
  return x


def resample_strides(state, strides: StrideWindows, samples_per_stride: int = 100) -> jnp.ndarray:
  """Linear resampling of every stride to ``samples_per_stride`` samples.

  Args:
    state: Float[Array, "T D"] (or ``"T"``).
    strides: stride windows (heel strike to heel strike).
    samples_per_stride: ``n``; sample ``k`` is at ``start + (stop - start) k / n`` (the closing
      heel strike is left to the next stride, unlike ``biomech.strides.resample``'s inclusive
      0..100 % grid, so concatenated strides repeat no sample).

  Returns:
    Float[Array, "S n D"]; invalid strides are 0.
  """
  x = _as_state(state)
  n_time = x.shape[0]
  start = jnp.asarray(strides.start)
  stop = jnp.asarray(strides.stop)
  frac = jnp.arange(samples_per_stride, dtype=x.dtype) / samples_per_stride
  pos = start[:, None].astype(x.dtype) + (stop - start)[:, None].astype(x.dtype) * frac[None, :]
  pos = jnp.clip(pos, 0, n_time - 1)
  i0 = jnp.clip(jnp.floor(pos).astype(jnp.int32), 0, n_time - 1)
  i1 = jnp.minimum(i0 + 1, n_time - 1)
  w = (pos - i0)[..., None]
  out = (1 - w) * x[i0] + w * x[i1]
  return jnp.where(jnp.asarray(strides.valid)[:, None, None], out, 0.0)


def concatenate_strides(resampled, valid, n_strides=None):
  """Concatenate the valid strides (in order) into one series; invalid ones move to the end.

  Args:
    resampled: Float[Array, "S n D"].
    valid: Bool[Array, "S"].
    n_strides: use at most this many valid strides (may be traced; equal counts across the
      controllers being compared). ``None``: all valid strides.

  Returns:
    ``(series, n_valid)``: Float[Array, "S*n D"] and the number of used samples (the rest is 0).
  """
  s, n, d = resampled.shape
  valid = jnp.asarray(valid, bool)
  order = jnp.argsort(~valid, stable=True)
  count = jnp.sum(valid)
  if n_strides is not None:
    count = jnp.minimum(count, n_strides)
  keep = jnp.arange(s) < count
  series = jnp.where(keep[:, None, None], resampled[order], 0.0).reshape(s * n, d)
  return series, (count * n).astype(jnp.int32)


def delay_embed(series, emb_dim: int, lag: int) -> jnp.ndarray:
  """Delay embedding ``X_i = [x_i, x_{i+L}, ..., x_{i+(m-1)L}]`` of a ``(N, D)`` series.

  Returns:
    Float[Array, "N-(m-1)L m*D"] (variables of delay 0 first, as ``nolds.delay_embedding`` for D=1).
  """
  x = _as_state(series)
  m = x.shape[0] - (emb_dim - 1) * lag
  if m < 1:
    raise ValueError(
      f"series: {x.shape[0]} samples are too few to embed with emb_dim={emb_dim}, lag={lag}"
    )
  return jnp.concatenate([x[k * lag : k * lag + m] for k in range(emb_dim)], axis=1)


def _neighbours(points, n_traj, min_tsep, chunk_size):
  """Nearest neighbour ``j < n_traj``, ``|i - j| > min_tsep`` of every row ``i``; (idx, found)."""
  m = points.shape[0]
  sq = jnp.sum(points * points, axis=1)
  col = jnp.arange(m)
  col_ok = col < n_traj
  block = m if chunk_size is None else min(chunk_size, m)
  n_blocks = -(-m // block)
  rows = jnp.arange(n_blocks * block).reshape(n_blocks, block)

  def one(r):
    rc = jnp.minimum(r, m - 1)
    d2 = sq[rc][:, None] + sq[None, :] - 2.0 * points[rc] @ points.T
    ok = col_ok[None, :] & (jnp.abs(r[:, None] - col[None, :]) > min_tsep)
    d2 = jnp.where(ok, d2, jnp.inf)
    return jnp.argmin(d2, axis=1), jnp.any(ok, axis=1)

  if n_blocks == 1:
    idx, found = one(rows[0])
  else:
    idx, found = jax.lax.map(one, rows)
  return idx.reshape(-1)[:m], found.reshape(-1)[:m]


def max_lyapunov(series, config: LyapunovConfig = LyapunovConfig(), n_valid=None) -> LyapunovResult:
  """Rosenstein's maximum Lyapunov exponent of one (multivariate) series.

  Args:
    series: Float[Array, "N D"] or Float[Array, "N"], e.g. concatenated resampled strides.
    config: static settings; with ``samples_per_stride = n`` the exponent is per stride.
    n_valid: samples of ``series`` in use (may be traced; the rest is padding). ``None``: all.

  Returns:
    :class:`LyapunovResult`.

  Raises:
    ValueError: if ``N`` is too short for the settings (``config.min_points()``).
  """
  x = _as_state(series)
  n, dim = x.shape
  if n < config.min_points():
    raise ValueError(
      f"series: {n} samples, but emb_dim={config.emb_dim}, lag={config.lag}, min_tsep="
      f"{config.min_tsep} and trajectory_len={config.trajectory_len} need at least "
      f"{config.min_points()}"
    )
  n_valid = jnp.asarray(n if n_valid is None else n_valid, jnp.int32)
  used = (jnp.arange(n) < n_valid)[:, None]
  count = jnp.maximum(n_valid, 1).astype(x.dtype)
  mean = jnp.sum(jnp.where(used, x, 0.0), axis=0) / count
  x = jnp.where(used, x - mean, 0.0)  # centred: the Gram expansion loses less to cancellation
  if config.standardize:
    sd = jnp.sqrt(jnp.sum(x * x, axis=0) / count)
    x = x / jnp.where(sd > 0, sd, 1.0)

  pts = delay_embed(x, config.emb_dim, config.lag)
  m_total = pts.shape[0]
  k_len = config.trajectory_len
  n_traj = n_valid - (config.emb_dim - 1) * config.lag - k_len + 1
  nb, found = _neighbours(pts, n_traj, config.min_tsep, config.chunk_size)
  ref = (jnp.arange(m_total) < n_traj) & found

  ks = jnp.arange(k_len)
  ia = jnp.minimum(jnp.arange(m_total)[:, None] + ks[None, :], m_total - 1)
  ib = jnp.minimum(nb[:, None] + ks[None, :], m_total - 1)

  def log_div(ia, ib, ref):
    d = jnp.sqrt(jnp.sum((pts[ia] - pts[ib]) ** 2, axis=-1))
    w = ref[:, None] & (d > 0)
    return jnp.sum(jnp.where(w, jnp.log(jnp.where(w, d, 1.0)), 0.0), axis=0), jnp.sum(w, axis=0)

  if config.chunk_size is None:
    total, pairs = log_div(ia, ib, ref)
  else:
    c = config.chunk_size
    pad = -m_total % c

    def shape(a):
      return jnp.pad(a, ((0, pad),) + ((0, 0),) * (a.ndim - 1)).reshape((-1, c) + a.shape[1:])

    tot, cnt = jax.lax.map(lambda a: log_div(*a), (shape(ia), shape(ib), shape(ref)))
    total, pairs = jnp.sum(tot, axis=0), jnp.sum(cnt, axis=0)
  div = jnp.where(pairs > 0, total / jnp.maximum(pairs, 1), -jnp.inf)

  first, last = config.fit_range
  w = ((ks >= first) & (ks <= last) & jnp.isfinite(div)).astype(x.dtype)
  y = jnp.where(w > 0, div, 0.0)
  kf = ks.astype(x.dtype)
  sw = jnp.sum(w)
  kbar = jnp.sum(w * kf) / jnp.maximum(sw, 1.0)
  ybar = jnp.sum(w * y) / jnp.maximum(sw, 1.0)
  sxx = jnp.sum(w * (kf - kbar) ** 2)
  slope = jnp.sum(w * (kf - kbar) * (y - ybar)) / jnp.where(sxx > 0, sxx, 1.0)
  n_ref = jnp.sum(ref)
  all_found = jnp.all(jnp.where(jnp.arange(m_total) < n_traj, found, True))
  ok = (n_traj >= 2 * config.min_tsep + 2) & all_found & (sw >= 2) & jnp.isfinite(slope)
  return LyapunovResult(slope * config.samples_per_stride, slope, div, n_ref, ok)


def stride_lyapunov(
  state, strides: StrideWindows, config: LyapunovConfig = LyapunovConfig(), n_strides=None
) -> LyapunovResult:
  """Local dynamic stability of one walker: resample its strides, concatenate, :func:`max_lyapunov`.

  Args:
    state: Float[Array, "T D"] gait state (e.g. joint angles and velocities; any units when
      ``config.standardize``).
    strides: stride windows of the recording (``S`` fixed; padding has ``valid = False``).
    config: settings (``samples_per_stride`` samples per stride; exponent per stride).
    n_strides: use the first this many valid strides (equal counts across compared controllers).

  Returns:
    :class:`LyapunovResult`; the exponent is per stride (1/stride).
  """
  rs = resample_strides(state, strides, config.samples_per_stride)
  series, n_valid = concatenate_strides(rs, strides.valid, n_strides)
  return max_lyapunov(series, config, n_valid)
