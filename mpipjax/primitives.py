"""Fitting an interaction primitive (IP) to demonstrations.

Each demonstration `n` is mapped to phase `phi_t = t / (T_n - 1)` and every channel `d` is fitted
by ridge least squares on a shared basis:

    w_{n,d} = (Phi^T Phi + lam T_n I)^{-1} Phi^T y_{n,d}

The weights of all channels are stacked channel-major into `w_n in R^{D B}`. The prior is the
sample mean `mu` and covariance `Sigma` of the `w_n` (plus a diagonal shrinkage), the phase
velocity prior is the mean and variance over demos of `1 / (T_n - 1)` (per sample), the
observation noise of channel `d` is its fit-residual MSE times a factor, and the per-weight
bounds (the MPC's constraints) are the min / max over demos, widened by a margin.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import basis as basis_lib
from mpipjax.config import FitConfig
from mpipjax.data import GROUPS, Demonstrations


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class ChannelLayout:
  """Static description of the channels and how their weights are stacked (no arrays)."""

  names: tuple[str, ...]
  groups: tuple[str, ...]
  units: tuple[str, ...]
  n_basis: int
  sample_rate: float
  cyclic: bool

  @property
  def n_channels(self) -> int:
    return len(self.names)

  @property
  def n_weights(self) -> int:
    return len(self.names) * self.n_basis

  def index(self, name: str) -> int:
    if name not in self.names:
      raise ValueError(f"unknown channel {name!r}; valid channels: {list(self.names)}")
    return self.names.index(name)

  def channels(self, group: str) -> tuple[int, ...]:
    if group not in GROUPS:
      raise ValueError(f"unknown group {group!r}; expected one of {GROUPS}")
    return tuple(i for i, g in enumerate(self.groups) if g == group)

  def weight_indices(self, channels) -> np.ndarray:
    """Indices into the stacked weight vector of the given channel indices."""
    b = self.n_basis
    return (
      np.concatenate([np.arange(d * b, (d + 1) * b) for d in channels]).astype(np.int32)
      if len(channels)
      else np.zeros((0,), np.int32)
    )


class IPModel(NamedTuple):
  """A fitted interaction primitive (a pytree; `layout` is static).

  Attributes:
    basis: the basis shared by every channel.
    layout: channel names, groups, units, basis count, sample rate, cyclic flag.
    weight_mean: `(W,)` prior mean of the stacked weights, `W = D B`.
    weight_cov: `(W, W)` prior covariance (shrunk).
    demo_weights: `(N, W)` the fitted weights of every demonstration.
    phase_velocity_mean: scalar, phase per sample.
    phase_velocity_var: scalar.
    observation_noise: `(D,)` noise variance `R_d` of every channel.
    weight_lo: `(W,)` lower bound of every weight (min over demos, with margin).
    weight_hi: `(W,)` upper bound.
    reconstruction_rmse: `(D,)` RMS fit residual of every channel (channel units).
  """

  basis: basis_lib.Basis
  layout: ChannelLayout
  weight_mean: jax.Array
  weight_cov: jax.Array
  demo_weights: jax.Array
  phase_velocity_mean: jax.Array
  phase_velocity_var: jax.Array
  observation_noise: jax.Array
  weight_lo: jax.Array
  weight_hi: jax.Array
  reconstruction_rmse: jax.Array

  def channel_weights(self, weights: jax.Array) -> jax.Array:
    """Reshape stacked weights `(..., W)` into `(..., D, B)`."""
    return weights.reshape(weights.shape[:-1] + (self.layout.n_channels, self.layout.n_basis))

  def trajectory(self, weights: jax.Array, phase: jax.Array) -> jax.Array:
    """Channels at `phase` `(...,)` for stacked weights `(W,)`: shape `phase.shape + (D,)`."""
    return jnp.einsum("...b,db->...d", self.basis(phase), self.channel_weights(weights))


def fit(demos: Demonstrations, config: FitConfig = FitConfig()) -> IPModel:
  """Fit an IP to demonstrations (NumPy, float64; the result is cast to JAX's default dtype).

  Args:
    demos: at least two demonstrations, each long enough for the basis.
    config: basis and prior settings.

  Returns:
    The `IPModel`, with the per-channel reconstruction RMSE in `reconstruction_rmse`.
  """
  if not isinstance(demos, Demonstrations):
    raise ValueError(f"demos: expected Demonstrations, got {type(demos).__name__}")
  demos.check_length(basis_lib.min_samples(config.basis))
  # jax.config declares its options at run time (_HAS_DYNAMIC_ATTRIBUTES), which mypy cannot see
  x64 = jax.config.jax_enable_x64  # type: ignore[attr-defined]
  b64 = basis_lib.make_basis(config.basis, dtype=np.float64 if x64 else None)
  n_basis = config.basis.n_basis
  d_count = len(demos.schema)

  rows: list[np.ndarray] = []
  sq_err, counts, sums, sq_sums = np.zeros(d_count), 0, 0.0, 0.0
  for y in demos.trajectories:
    t = y.shape[0]
    phi = np.linspace(0.0, 1.0, t)
    feats = np.asarray(b64(phi), dtype=np.float64)  # (T, B)
    lhs = feats.T @ feats + config.ridge * t * np.eye(n_basis)
    w = np.linalg.solve(lhs, feats.T @ y)  # (B, D)
    sq_err += ((feats @ w - y) ** 2).sum(axis=0)
    counts += t
    sums = sums + y.sum(axis=0)
    sq_sums = sq_sums + (y**2).sum(axis=0)
    rows.append(w.T.reshape(-1))  # channel-major
  weights = np.stack(rows)  # (N, W)
  mse = sq_err / counts
  channel_var = np.maximum(sq_sums / counts - (sums / counts) ** 2, 0.0)

  mu = weights.mean(axis=0)
  sigma = np.cov(weights, rowvar=False, ddof=1).reshape(len(mu), len(mu))
  diag = np.diag(sigma).reshape(d_count, n_basis).mean(axis=1)  # per channel
  floor = np.repeat(np.maximum(diag, 1e-12), n_basis)
  sigma = 0.5 * (sigma + sigma.T) + np.diag(config.shrinkage * floor)

  lengths = demos.lengths.astype(np.float64)
  velocity = 1.0 / (lengths - 1.0)
  lo, hi = weights.min(axis=0), weights.max(axis=0)
  span = hi - lo
  lo, hi = lo - config.bound_margin * span, hi + config.bound_margin * span

  noise = np.maximum(mse * config.noise_factor, config.noise_floor * np.maximum(channel_var, 1e-12))
  layout = ChannelLayout(
    demos.schema.names,
    demos.schema.groups,
    demos.schema.units,
    n_basis,
    demos.sample_rate,
    config.cyclic,
  )
  f = lambda x: jnp.asarray(x, dtype=jnp.asarray(0.0).dtype)
  return IPModel(
    basis=basis_lib.make_basis(config.basis),
    layout=layout,
    weight_mean=f(mu),
    weight_cov=f(sigma),
    demo_weights=f(weights),
    phase_velocity_mean=f(velocity.mean()),
    phase_velocity_var=f(velocity.var(ddof=1) if len(velocity) > 1 else 0.0),
    observation_noise=f(noise),
    weight_lo=f(lo),
    weight_hi=f(hi),
    reconstruction_rmse=f(np.sqrt(mse)),
  )


def reconstruction_report(model: IPModel) -> dict[str, float]:
  """Per-channel RMS reconstruction error of the fit, keyed by channel name."""
  return {n: float(e) for n, e in zip(model.layout.names, np.asarray(model.reconstruction_rmse))}
