"""Model-predictive control over the control basis weights (paper Sec. 3.3, made exact).

From the filter's posterior ensemble take the sample mean `mu` and covariance `Sigma` of the
stacked weights, blended toward the IP prior covariance `Sigma_0`, shrunk toward the diagonal and
ridged (``shrunk_posterior``):

    Sigma_b = (1 - lam) Sigma + lam Sigma_0,
    Sigma_s = (1 - s) Sigma_b + s diag(Sigma_b) + r diag(sigma_ch^2) + eps I,

with `sigma_ch^2` the mean diagonal of each weight's channel block. Why the prior blend (default
`lam = 0.5`; `lam = 0` is the pure posterior): once the filter has seen a channel that reveals
the control (the prosthesis ankle angle), the posterior's control variance collapses and the
regression `Sigma_xu Sigma_uu^{-1}` of the collapsed ensemble is fitted to residual noise. On the
synthetic strides (knee force linear in the control; ``tests/test_mpc.py``) the knee-reduction
optimum of the pure posterior promised -530 N where the true change was -80 N; with `lam = 0.5`
it predicts -135 N for a true -138 N. The mean stays the posterior's. A limit no covariance
choice removes: the box (per-weight min / max over the demonstrations) admits control *shapes*
the demonstrations never varied, and along those the conditional extrapolates; with a
control-change penalty the optimum moves partly along them and the prediction is optimistic
(-100 N predicted for a true -33 N: the right direction, three times too large).

Split the weights into the control weights `u` (the configured control channels) and the rest
`x`. The predicted weights of every non-control channel given candidate control weights `v` are
(``predictive_map``)

    "conditional" (default):  E[w_x | w_u = v] = mu_x + Sigma_xu Sigma_uu^{-1} (v - mu_u),
    "paper":                  w_x = Sigma_xu v,

the second being the authors' notebook form of the paper's `Cov(w_x, w_x) · w_u` (the raw
cross-covariance, no mean; offered for fidelity runs only: its "forces" are not in force units).
`Sigma_uu^{-1}` is applied by a Cholesky solve. Either way `w(v) = c + P v` is affine in `v`.

The cost over the signal horizon `[phi, phi + H_x]` and the control horizon `[phi, phi + H_u]`
(``phi`` = the filter's circular-mean phase; horizons past 1 wrap for cyclic models) is a
weighted sum of named terms (``mpipjax.costs``):

    J(v) = sum_l (alpha_l / s_l) T_l(v),   T_l(v) = v^T H_l v + 2 g_l^T v + c_l  (+ user terms),

with the quadratic terms in closed form through Gram matrices `G = ∫ Phi Phi^T`, e.g.
`∫ (Phi^T w_knee(v))^2 = (a + B v)^T G (a + B v)`, and anything else by Gauss–Legendre
quadrature. Everything that does not depend on `v` is computed once, outside the solver loop
(``prepare`` -> ``Problem``).

Solver: projected gradient. An optax optimiser (default Adam) proposes a step in box-normalised
coordinates `z = (v - lo) / (hi - lo)` (so the learning rate is a fraction of the box width per
step and the same rate fits every channel's units), then ``optax.projections.projection_box``
maps the iterate back into `[lo, hi]` (the per-weight min / max over the demonstrations):

    v_{k+1} = Proj_[lo, hi](v_k + eta_k (hi - lo) * d_k),   d_k = opt((hi - lo) * grad J(v_k)),
    eta_k = eta * f^(k / (T - 1))      (exponential decay from eta to f eta),

for a fixed `T` iterations in ``lax.scan`` (differentiable and uniform under ``vmap``), from `K`
candidate starts at once (``vmap``): the posterior mean, the IP prior mean, the ensemble members'
control weights, then uniform random points in the box, truncated / filled to `K` in that order.
The best finite candidate wins; the command is `Phi_u(phi)^T v*`.

The fast solver (``MPCConfig.optimizer = "fista"``) uses what is known: every built-in cost is a
box-constrained quadratic with a known Hessian. It rescales the problem to the box-normalised,
Jacobi-scaled coordinates `y` (unit diagonal, spectrum within [-1, 1]: well conditioned in
float32 too, ``scale_box_qp``), runs FISTA with adaptive restart at step 1/L for `T` iterations
(``box_qp_fista``), and finishes the best candidate with active-set Newton steps
(``box_qp_polish``), which land on the exact optimum once the active set is found. On random
MPC-shaped problems 30 iterations reach the exact optimum to 1e-6 relative (``bench.mpc``);
the learning-rate numbers are unused. User terms (not quadratic) keep the Adam path.

Control subspace (``MPCConfig.control_subspace = r >= 1``): the MPC moves the control weights
only along the `r` principal directions `B` of the IP prior's control-weight covariance, through
the posterior mean, `v = mu_u + B z`: the control shapes the demonstrations actually varied.
Every step is projected onto that subspace and every iterate is made feasible by alternating
projections onto the subspace and the box, ending in the box (so a bound may pull an iterate
slightly off the subspace; the command never leaves the box). On the simulated amputee 96% of
the prior control-weight variance lies along one (uniform-shift) direction, and the conditional's
gains along the others are fitted to tiny, confounded variation.

Staying where the data are. The box admits control shapes the demonstrations never varied (see
above); two tools keep the control weights near the demonstrated distribution `N(mu_c,
Sigma_c)` (the IP prior's control block, regularised by ``costs.control_prior``):

* the cost term ``control_mahalanobis``, `(v - mu_c)^T Sigma_c'^{-1} (v - mu_c)` (weight 0 by
  default), a soft penalty in closed form like the other quadratic terms;
* a hard trust region (``MPCConfig.use_trust_region``, radius ``MPCParams.trust_region`` = `rho`
  in prior standard deviations): the feasible set becomes the box intersected with the
  ellipsoid `(v - mu_c)^T Sigma_c'^{-1} (v - mu_c) <= rho^2`. Every iterate is made feasible by
  alternating projections (ellipsoid, box; with a control subspace: subspace, ellipsoid, box),
  the ellipsoid's the exact Euclidean projection in the box-normalised coordinates (Newton on
  the secular equation, ``project_ellipsoid``), then pulled radially toward `mu_c` into the
  ellipsoid (``shrink_into_ellipsoid``); `mu_c` lies in the box (the box is the demonstrations'
  min / max, widened), so the result lies in both. A point already in both is left alone.

Static settings (shapes, iteration counts, optimiser, quadrature) live in ``MPCConfig``; traced
numbers (cost weights, scales, horizons, learning rate, shrinkage) in ``MPCParams``, so sweeps and
ablations are ``vmap``s and never recompile.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from optax.projections import projection_box

from mpipjax import costs as costs_lib
from mpipjax import enkf
from mpipjax.config import CostWeights, MPCSection
from mpipjax.costs import CostConfig, QuadraticTerms
from mpipjax.primitives import IPModel

PREDICTIONS = ("conditional", "paper")
# "fista" is the accelerated projected gradient with a Newton polish (``box_qp_fista``); the
# others are optax optimisers (``learning_rate`` / ``final_learning_rate`` set their steps).
OPTIMIZERS = (
  "fista",
  "adam",
  "nadam",
  "amsgrad",
  "adabelief",
  "adamax",
  "yogi",
  "rmsprop",
  "sgd",
  "lion",
)
# Under the square root of Adam-type second moments: keeps the unrolled gradient finite when a
# coordinate's gradient is exactly zero (optax's documented use of eps_root for meta-gradients).
_EPS_ROOT = 1e-20
STATUS_OK = 0
STATUS_FALLBACK = 1  # no candidate had a finite cost: the clipped posterior mean is returned


@dataclasses.dataclass(frozen=True)
class MPCConfig:
  """Static (shape-fixing) MPC settings; hashable, so it can be a static argument of ``jit``.

  Attributes:
    cost: which channels each cost term uses, plus user terms.
    prediction: "conditional" (Gaussian conditional, default) or "paper" (raw cross-covariance).
    n_candidates: `K` candidate starts solved in parallel.
    iterations: `T` projected-gradient iterations per candidate.
    optimizer: "fista" (the accelerated projected gradient with a Newton polish, see above;
      with user terms it runs Adam), or the name of an optax optimiser (one of ``OPTIMIZERS``),
      built with learning rate 1, its updates scaled by the traced schedule of ``MPCParams``.
    quadrature_order: Gauss–Legendre nodes per panel (non-quadratic terms, symmetry).
    quadrature_panels: panels per horizon piece; `Q = 2 panels order` nodes in all.
    grid_size: phases of the predicted trajectories returned over the signal horizon.
    unroll: ``lax.scan`` unroll of the solver loop (speed only).
    control_subspace: 0: the control weights move freely in their box; `r >= 1`: only along
      the `r` principal directions of the IP prior's control-weight covariance (see above).
    use_trust_region: project onto the Mahalanobis trust region too (radius
      ``MPCParams.trust_region``; a radius of 0 there then switches it off per setting). Off:
      the projection is the box's alone, as without a trust region.
  """

  cost: CostConfig = CostConfig()
  prediction: Literal["conditional", "paper"] = MPCSection.prediction
  n_candidates: int = MPCSection.n_candidates
  iterations: int = MPCSection.iterations
  optimizer: str = MPCSection.optimizer
  quadrature_order: int = MPCSection.quadrature_order
  quadrature_panels: int = MPCSection.quadrature_panels
  grid_size: int = MPCSection.grid_size
  unroll: int = MPCSection.unroll
  control_subspace: int = MPCSection.control_subspace
  use_trust_region: bool = MPCSection.trust_region > 0

  def __post_init__(self):
    if not isinstance(self.cost, CostConfig):
      raise ValueError(f"cost: expected a CostConfig, got {type(self.cost).__name__}")
    if self.prediction not in PREDICTIONS:
      raise ValueError(f"prediction: expected one of {PREDICTIONS}, got {self.prediction!r}")
    if self.optimizer not in OPTIMIZERS:
      raise ValueError(f"optimizer: expected one of {OPTIMIZERS}, got {self.optimizer!r}")
    for name in (
      "n_candidates",
      "iterations",
      "quadrature_order",
      "quadrature_panels",
      "grid_size",
      "unroll",
    ):
      v = getattr(self, name)
      if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
        raise ValueError(f"{name}: expected a positive integer, got {v!r}")
    v = self.control_subspace
    if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
      raise ValueError(f"control_subspace: expected an integer >= 0 (0 = no subspace), got {v!r}")
    if not isinstance(self.use_trust_region, (bool, np.bool_)):
      raise ValueError(f"use_trust_region: expected a bool, got {self.use_trust_region!r}")


class MPCParams(NamedTuple):
  """Traced MPC numbers: changing them never recompiles (sweeps and ablations vmap over them).

  Attributes:
    cost_weights: `(L,)` `alpha_l`, in ``config.cost.term_names`` order (``costs.weight_vector``).
    term_scales: `(L,)` `s_l > 0` dividing each term (``costs.term_scales``; ones for raw terms).
    signal_horizon: `H_x` in phase units, in (0, 1].
    control_horizon: `H_u` in phase units, in (0, 1].
    learning_rate: `eta`, the first step as a fraction of the box width.
    final_learning_rate: `f`, the last step's rate relative to `eta` (exponential decay).
    shrinkage: `s` in [0, 1], shrinkage of the posterior covariance toward its diagonal.
    ridge: `r >= 0`, ridge on the diagonal relative to each channel's mean weight variance.
    prior_blend: `lam` in [0, 1], weight of the IP prior covariance in the covariance blend.
    mahalanobis_floor: `f` in [0, 1], eigenvalue floor of the prior control-weight covariance
      relative to its largest eigenvalue (``costs.control_prior``).
    mahalanobis_ridge: `r >= 0`, ridge on that covariance relative to its largest eigenvalue.
    trust_region: `rho >= 0`, the trust region's Mahalanobis radius (prior standard deviations);
      used with ``MPCConfig.use_trust_region`` only; 0 = off.
  """

  cost_weights: jax.Array
  term_scales: jax.Array
  signal_horizon: jax.Array
  control_horizon: jax.Array
  learning_rate: jax.Array
  final_learning_rate: jax.Array
  shrinkage: jax.Array
  ridge: jax.Array
  prior_blend: jax.Array
  mahalanobis_floor: jax.Array
  mahalanobis_ridge: jax.Array
  trust_region: jax.Array


DEFAULT_COST = CostWeights().as_dict()  # knee-force reduction, a small control-change term
# Defaults of the traced scalars of ``MPCParams``: config.MPCSection's, what a config file
# without [mpc] runs.
PARAM_DEFAULTS = MPCSection().param_values()


def default_params(
  model: IPModel | None,
  config: MPCConfig = MPCConfig(),
  cost: Mapping[str, float] | None = None,
  **overrides,
) -> MPCParams:
  """MPC params with checked values.

  Args:
    model: the fitted IP (for the default term scales); `None` gives unit scales.
    config: the static config (term order).
    cost: `{term name: weight}`; default ``DEFAULT_COST`` (knee-force reduction with a small
      control-change penalty).
    **overrides: any other ``MPCParams`` field by name.

  Raises:
    ValueError: unknown term or param names, horizons outside (0, 1], a non-positive learning
      rate, shrinkage outside [0, 1], ...
  """
  dtype = model.weight_mean.dtype if model is not None else jnp.asarray(0.0).dtype
  weights = costs_lib.weight_vector(config.cost, DEFAULT_COST if cost is None else cost, dtype)
  scales = (
    costs_lib.term_scales(model, config.cost)
    if model is not None
    else jnp.ones((config.cost.n_terms,), dtype)
  )
  base = dict(cost_weights=weights, term_scales=scales, **PARAM_DEFAULTS)
  unknown = set(overrides) - set(base)
  if unknown:
    raise ValueError(f"unknown MPC param(s) {sorted(unknown)}; valid: {sorted(base)}")
  base.update(overrides)
  params = MPCParams(**{k: jnp.asarray(v, dtype) for k, v in base.items()})
  check_params(params, config)
  return params


def _concrete(x) -> bool:
  return not isinstance(x, jax.core.Tracer)


def check_params(params: MPCParams, config: MPCConfig) -> None:
  """ValueError naming the field for bad shapes (always) or bad values (when concrete)."""
  n = config.cost.n_terms
  for name in ("cost_weights", "term_scales"):
    if jnp.shape(getattr(params, name)) != (n,):
      raise ValueError(
        f"{name}: expected shape ({n},) for terms {list(config.cost.term_names)}, "
        f"got {jnp.shape(getattr(params, name))}"
      )
  for name in PARAM_DEFAULTS:
    if jnp.shape(getattr(params, name)) != ():
      raise ValueError(f"{name}: expected a scalar, got shape {jnp.shape(getattr(params, name))}")
  check_values(params)
  if not config.use_trust_region and _concrete(params.trust_region):
    if np.any(np.asarray(params.trust_region) != 0):
      raise ValueError(
        f"trust_region: a radius > 0 ({np.asarray(params.trust_region)}) needs "
        "MPCConfig(use_trust_region=True) (the projection is static; a config file with "
        "mpc.trust_region > 0 sets it)"
      )


def check_values(params: MPCParams) -> None:
  """ValueError naming the field for values out of range (concrete fields only; any shape, so a
  batch of settings is checked element by element, and the message names the index of each of
  the first bad entries: for a batch of walkers, the leading index is the walker's)."""
  checks: list[tuple[str, Callable[[np.ndarray], np.ndarray], str]] = [
    ("cost_weights", np.isfinite, "finite"),
    ("term_scales", lambda x: (x > 0) & np.isfinite(x), "finite and > 0"),
    ("signal_horizon", lambda x: (0 < x) & (x <= 1), "in (0, 1] (phase units)"),
    ("control_horizon", lambda x: (0 < x) & (x <= 1), "in (0, 1] (phase units)"),
    ("learning_rate", lambda x: np.isfinite(x) & (x > 0), "> 0"),
    ("final_learning_rate", lambda x: np.isfinite(x) & (x > 0), "> 0"),
    ("shrinkage", lambda x: (0 <= x) & (x <= 1), "in [0, 1]"),
    ("ridge", lambda x: np.isfinite(x) & (x >= 0), ">= 0"),
    ("prior_blend", lambda x: (0 <= x) & (x <= 1), "in [0, 1]"),
    ("mahalanobis_floor", lambda x: (0 <= x) & (x <= 1), "in [0, 1]"),
    ("mahalanobis_ridge", lambda x: np.isfinite(x) & (x >= 0), ">= 0"),
    ("trust_region", lambda x: np.isfinite(x) & (x >= 0), ">= 0 (0 = off)"),
  ]
  for name, ok, what in checks:
    v = getattr(params, name)
    if _concrete(v):
      v = np.asarray(v)
      bad = ~ok(v)
      if np.any(bad):
        if v.ndim == 0:
          raise ValueError(f"{name}: expected {what}, got {v}")
        where = [tuple(int(k) for k in i) for i in np.argwhere(bad)[:4]]
        listed = ", ".join(f"{v[i]} at index {i[0] if len(i) == 1 else i}" for i in where)
        more = f" ({int(bad.sum())} bad entries in all)" if bad.sum() > len(where) else ""
        raise ValueError(f"{name}: expected {what}, got {listed}{more}")


def control_weight_indices(model: IPModel, config: MPCConfig) -> np.ndarray:
  """Indices of the control weights `u` in the stacked weight vector (static)."""
  ch = costs_lib.resolve(config.cost, model.layout)
  return model.layout.weight_indices(ch.control)


def validate(model: IPModel, config: MPCConfig, params: MPCParams | None = None) -> None:
  """Structural checks (channels, shapes) and, for concrete arrays, value checks (bounds).

  Raises:
    ValueError: a configured channel is missing, a control channel is not in the control
      group, the control weight bounds have `lo > hi` or are not finite, or bad params.
  """
  if not isinstance(config, MPCConfig):
    raise ValueError(f"config: expected an MPCConfig, got {type(config).__name__}")
  iu = control_weight_indices(model, config)
  if config.control_subspace > iu.size:
    raise ValueError(
      f"control_subspace: at most the {iu.size} control weights, got {config.control_subspace}"
    )
  lo, hi = model.weight_lo, model.weight_hi
  if _concrete(lo) and _concrete(hi):
    lo, hi = np.asarray(lo)[iu], np.asarray(hi)[iu]
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
      raise ValueError("weight_lo/weight_hi: control weight bounds must be finite")
    bad = np.nonzero(lo > hi)[0]
    if bad.size:
      raise ValueError(
        f"weight_lo/weight_hi: control weight bounds have lo > hi at "
        f"{bad.size} weight(s), first at control weight {int(bad[0])} "
        f"(lo={lo[bad[0]]:.4g} > hi={hi[bad[0]]:.4g})"
      )
  if params is not None:
    check_params(params, config)


# ---- posterior and prediction -----------------------------------------------------------


def shrunk_posterior(model: IPModel, state: enkf.FilterState, shrinkage, ridge, prior_blend=0.0):
  """Sample mean `(W,)` and shrunk covariance `(W, W)` of the ensemble's weights.

      Sigma_b = (1 - lam) Sigma + lam Sigma_0
      Sigma_s = (1 - s) Sigma_b + s diag(Sigma_b) + r diag(sigma_ch^2) + eps I

  `Sigma` is the ensemble's sample covariance, `Sigma_0` the IP prior's (``model.weight_cov``),
  `sigma_ch^2` the mean variance of the weights of each weight's channel (so the ridge is
  relative to each channel's units), `eps` the square root of the dtype's smallest normal
  number (keeps a fully collapsed ensemble factorisable).
  """
  mean, cov = shrunk_posterior_columns(
    model, state, np.arange(model.weight_mean.shape[0]), shrinkage, ridge, prior_blend
  )
  return mean, cov


def shrunk_posterior_columns(
  model: IPModel, state: enkf.FilterState, control_index, shrinkage, ridge, prior_blend=0.0
):
  """``shrunk_posterior``'s mean `(W,)` and the columns `Sigma_s[:, iu]` `(W, U)` of its
  covariance (the control columns are all that ``predictive_map`` reads, at `U / W` of the cost
  of the full matrix; every index gives the full matrix)."""
  iu = np.asarray(control_index)
  w = state.weights
  e = w.shape[0]
  mean = w.mean(axis=0)
  a = w - mean
  cols = a.T @ a[:, iu] / (e - 1)
  d = jnp.sum(a * a, axis=0) / (e - 1)
  cols = (1 - prior_blend) * cols + prior_blend * model.weight_cov[:, iu]
  d = (1 - prior_blend) * d + prior_blend * jnp.diag(model.weight_cov)
  b = model.layout.n_basis
  per_channel = jnp.repeat(d.reshape(-1, b).mean(axis=1), b)
  eps = jnp.sqrt(jnp.finfo(cols.dtype).tiny)
  cols = (1 - shrinkage) * cols
  cols = cols.at[iu, np.arange(iu.size)].add(shrinkage * d[iu] + ridge * per_channel[iu] + eps)
  return mean, cols.at[iu].set(0.5 * (cols[iu] + cols[iu].T))


def predictive_map(mean, cov, control_index, prediction: str = "conditional"):
  """The affine prediction `w(v) = c + P v` of all stacked weights from control weights `v`.

  Args:
    mean: `(W,)` weight mean `mu`.
    cov: `(W, W)` weight covariance `Sigma` (positive definite on the control block), or only
      its control columns `Sigma[:, iu]` `(W, U)` (``shrunk_posterior_columns``).
    control_index: `(U,)` static indices of the control weights.
    prediction: "conditional": `w_x = mu_x + Sigma_xu Sigma_uu^{-1} (v - mu_u)` by Cholesky;
      "paper": `w_x = Sigma_xu v`. Control weights are `v` itself in both.

  Returns:
    `(c (W,), P (W, U))`.
  """
  if prediction not in PREDICTIONS:
    raise ValueError(f"prediction: expected one of {PREDICTIONS}, got {prediction!r}")
  iu = np.asarray(control_index)
  n = mean.shape[0]
  if cov.shape not in ((n, n), (n, iu.size)):
    raise ValueError(f"cov: expected shape {(n, n)} or {(n, iu.size)}, got {cov.shape}")
  cols = cov[:, iu] if cov.shape[1] == n else cov
  ix = np.setdiff1d(np.arange(n), iu)
  s_xu = cols[ix]
  if prediction == "conditional":
    chol = jnp.linalg.cholesky(cols[iu])
    b_x = jax.scipy.linalg.cho_solve((chol, True), s_xu.T).T  # Sigma_xu Sigma_uu^{-1}
    a_x = mean[ix] - b_x @ mean[iu]
  else:
    b_x, a_x = s_xu, jnp.zeros((ix.size,), mean.dtype)
  offset = jnp.zeros((n,), mean.dtype).at[ix].set(a_x)
  gain = (
    jnp.zeros((n, iu.size), mean.dtype)
    .at[ix]
    .set(b_x)
    .at[iu]
    .set(jnp.eye(iu.size, dtype=mean.dtype))
  )
  return offset, gain


# ---- the problem ------------------------------------------------------------------------


class Problem(NamedTuple):
  """Everything the solver needs that does not depend on `v` (built once per control tick).

  Attributes:
    phase: `()` current phase `phi`.
    lower: `(U,)` control weight lower bounds.
    upper: `(U,)` upper bounds.
    control_mean: `(U,)` posterior mean `mu_u` of the control weights.
    starts: `(S, U)` deterministic candidate starts (posterior mean, prior mean, members).
    terms: every term's quadratic form (``costs.QuadraticTerms``, `L` rows).
    offset: `(W,)` `c` of the predicted weights `w(v) = c + P v`.
    gain: `(W, U)` `P`.
    nodes: `(Q,)` quadrature phases over the signal horizon.
    node_weights: `(Q,)` quadrature weights.
    node_offset: `(Q, D)` every channel at the nodes at `v = 0`.
    node_gain: `(Q, D, U)` its derivative in `v` (trajectories at the nodes are affine in `v`).
    directions: `(U, r)` orthonormal directions the control weights may move along (through
      ``control_mean``), or ``None``: every direction (``MPCConfig.control_subspace``).
    trust: the Mahalanobis trust region (``TrustRegion``), or ``None``: none
      (``MPCConfig.use_trust_region``).
  """

  phase: jax.Array
  lower: jax.Array
  upper: jax.Array
  control_mean: jax.Array
  starts: jax.Array
  terms: QuadraticTerms
  offset: jax.Array
  gain: jax.Array
  nodes: jax.Array
  node_weights: jax.Array
  node_offset: jax.Array
  node_gain: jax.Array
  directions: jax.Array | None = None
  trust: TrustRegion | None = None


class TrustRegion(NamedTuple):
  """The ellipsoid `(v - c)^T P (v - c) <= rho^2` in the metric of the box-normalised coordinates.

  With `u = (v - c) / s` (`s` the box widths, 1 where a weight is fixed) the ellipsoid is
  `u^T M u <= rho^2`, `M = S P S = Q diag(d) Q^T`.

  Attributes:
    center: `(U,)` `c` = `mu_c`, the prior mean of the control weights.
    scale: `(U,)` `s`.
    vectors: `(U, U)` `Q`.
    values: `(U,)` `d > 0`.
    radius: `()` `rho` (inf: no trust region; a radius of 0 in ``MPCParams`` means that).
  """

  center: jax.Array
  scale: jax.Array
  vectors: jax.Array
  values: jax.Array
  radius: jax.Array


def trust_region(center, precision, lower, upper, radius) -> TrustRegion:
  """The ``TrustRegion`` of `(v - center)^T precision (v - center) <= radius^2` for the box
  `[lower, upper]` (whose widths set the projection's metric); `radius <= 0` means none."""
  span = upper - lower
  s = jnp.where(span > 0, span, 1.0)
  m = s[:, None] * precision * s[None, :]
  d, q = jnp.linalg.eigh(0.5 * (m + m.T))
  d = jnp.maximum(d, jnp.finfo(d.dtype).tiny)
  r = jnp.where(radius > 0, radius, jnp.inf)
  return TrustRegion(center, s, q, d, r)


_NEWTON_STEPS = 12  # Newton steps of the ellipsoid projection's secular equation


def _trust_coords(trust: TrustRegion, v):
  """`y = Q^T (v - c) / s` (..., U) and the squared radius `sum d y^2` (...)."""
  y = ((v - trust.center) / trust.scale) @ trust.vectors
  return y, jnp.sum(trust.values * y**2, axis=-1)


def project_ellipsoid(trust: TrustRegion, v):
  """Euclidean projection of `v` (..., U) onto the trust region's ellipsoid, in the metric of
  the box-normalised coordinates: `argmin ||(x - v) / s||^2` over the ellipsoid.

  In the eigenbasis the solution is `y_i / (1 + mu d_i)`, with `mu >= 0` the root of the secular
  equation `1 / ||y(mu)||_d - 1 / rho = 0` (concave in `mu`, so Newton from `mu = 0` increases
  monotonically to the root; ``_NEWTON_STEPS`` fixed steps). Inside the ellipsoid `v` itself.
  The last few ulps may lie outside: ``shrink_into_ellipsoid`` ends every feasibility step.
  """
  y, r2 = _trust_coords(trust, v)
  d = trust.values
  dtype = y.dtype
  tiny = jnp.finfo(dtype).tiny
  outside = r2 > trust.radius**2
  inv_rho = jnp.where(jnp.isfinite(trust.radius), 1.0 / trust.radius, 0.0)
  y_safe = jnp.where(outside[..., None], y, 1.0)  # finite Newton steps (and gradients) inside

  def newton(_, mu):
    den = 1.0 + mu[..., None] * d
    q = jnp.maximum(jnp.sum(d * y_safe**2 / den**2, axis=-1), tiny)
    dq = jnp.maximum(jnp.sum(d**2 * y_safe**2 / den**3, axis=-1), tiny)
    return jnp.maximum(mu + (q**1.5 * inv_rho - q) / dq, 0.0)

  mu = jax.lax.fori_loop(0, _NEWTON_STEPS, newton, jnp.zeros(y.shape[:-1], dtype))
  z = (y_safe / (1.0 + mu[..., None] * d)) @ trust.vectors.T
  return jnp.where(outside[..., None], trust.center + trust.scale * z, v)


def shrink_into_ellipsoid(trust: TrustRegion, v):
  """`v` (..., U) pulled radially toward the centre onto the ellipsoid where it is outside:
  `c + t (v - c)`, `t = min(1, rho / ||v - c||_P)` (inside: `v` itself)."""
  _, r2 = _trust_coords(trust, v)
  outside = r2 > trust.radius**2
  t = jnp.where(outside, trust.radius / jnp.sqrt(jnp.where(outside, r2, 1.0)), 1.0)
  return jnp.where(outside[..., None], trust.center + t[..., None] * (v - trust.center), v)


def principal_control_directions(model: IPModel, control_index, r: int) -> jax.Array:
  """`(U, r)` top-`r` eigenvectors of the prior covariance of the control weights."""
  _, vecs = costs_lib.control_prior_eigh(model, control_index)  # ascending eigenvalues
  return vecs[:, ::-1][:, :r]


def prepare(
  model: IPModel, state: enkf.FilterState, config: MPCConfig, params: MPCParams
) -> Problem:
  """Build the ``Problem`` of one control tick from a filter state (pure, jittable)."""
  validate(model, config, params)
  layout = model.layout
  ch = costs_lib.resolve(config.cost, layout)
  iu = layout.weight_indices(ch.control)
  phase, _ = enkf.phase_stats(model, state)
  mean, cols = shrunk_posterior_columns(
    model, state, iu, params.shrinkage, params.ridge, params.prior_blend
  )
  offset, gain = predictive_map(mean, cols, iu, config.prediction)
  mu_u = mean[iu]
  mu_c, precision = costs_lib.control_prior(
    model, iu, params.mahalanobis_floor, params.mahalanobis_ridge
  )
  nodes, node_w = costs_lib.horizon_nodes(
    phase, params.signal_horizon, layout.cyclic, config.quadrature_order, config.quadrature_panels
  )
  terms = costs_lib.quadratic_terms(
    model.basis,
    layout,
    config.cost,
    ch,
    offset,
    gain,
    mu_u,
    phase,
    params.signal_horizon,
    params.control_horizon,
    nodes,
    node_w,
    mu_c,
    precision,
  )
  feats = model.basis(nodes)  # (Q, B)
  d, b = layout.n_channels, layout.n_basis
  node_offset = jnp.einsum("qb,db->qd", feats, offset.reshape(d, b))
  node_gain = jnp.einsum("qb,dbu->qdu", feats, gain.reshape(d, b, -1))
  starts = jnp.concatenate([mu_u[None], model.weight_mean[iu][None], state.weights[:, iu]])
  directions = (
    principal_control_directions(model, iu, config.control_subspace)
    if config.control_subspace
    else None
  )
  lower, upper = model.weight_lo[iu], model.weight_hi[iu]
  trust = (
    trust_region(mu_c, precision, lower, upper, params.trust_region)
    if config.use_trust_region
    else None
  )
  return Problem(
    phase,
    lower,
    upper,
    mu_u,
    starts,
    terms,
    offset,
    gain,
    nodes,
    node_w,
    node_offset,
    node_gain,
    directions,
    trust,
  )


def quadratic_problem(hessian, linear, constant, lower, upper, starts=None) -> Problem:
  """A generic box QP `min v^T H v + 2 g^T v + c, lo <= v <= hi` as a one-term ``Problem``.

  Used by the tests and the benchmark (random problems, exact references). Solve it with an
  ``MPCConfig`` whose cost has no user terms and ``MPCParams`` with one cost weight and scale
  (``qp_params``).
  """
  hessian, linear = jnp.asarray(hessian), jnp.asarray(linear)
  u = linear.shape[-1]
  dtype = hessian.dtype
  lower, upper = jnp.asarray(lower, dtype), jnp.asarray(upper, dtype)
  if starts is None:
    starts = (0.5 * (lower + upper))[None]
  terms = QuadraticTerms(
    0.5 * (hessian + hessian.T)[None], linear[None], jnp.asarray(constant, dtype)[None]
  )
  zq = jnp.zeros((0,), dtype)
  return Problem(
    jnp.zeros((), dtype),
    lower,
    upper,
    jnp.asarray(starts)[0],
    jnp.asarray(starts),
    terms,
    jnp.zeros((u,), dtype),
    jnp.eye(u, dtype=dtype),
    zq,
    zq,
    jnp.zeros((0, 1), dtype),
    jnp.zeros((0, 1, u), dtype),
  )


def qp_params(dtype=None, **overrides) -> MPCParams:
  """``MPCParams`` for a ``quadratic_problem`` (one term, weight 1, scale 1)."""
  dtype = dtype or jnp.asarray(0.0).dtype
  base = dict(
    cost_weights=jnp.ones((1,), dtype),
    term_scales=jnp.ones((1,), dtype),
    signal_horizon=1.0,
    control_horizon=1.0,
    learning_rate=0.1,
    final_learning_rate=1e-2,
    shrinkage=0.0,
    ridge=0.0,
    prior_blend=0.0,
    mahalanobis_floor=0.0,
    mahalanobis_ridge=0.0,
    trust_region=0.0,
  )
  base.update(overrides)
  return MPCParams(**{k: jnp.asarray(v, dtype) for k, v in base.items()})


# ---- the solver -------------------------------------------------------------------------


class SolverStats(NamedTuple):
  """Diagnostics of one solve.

  Attributes:
    status: ``STATUS_OK`` or ``STATUS_FALLBACK`` (no finite candidate; posterior mean used).
    best_index: which candidate won.
    n_finite: how many candidates ended with a finite cost.
    start_cost: the winning candidate's cost at its start.
    projected_gradient_norm: `||Proj(z - grad_z J) - z||` at the solution, in box-normalised
      coordinates (0 at a KKT point).
  """

  status: jax.Array
  best_index: jax.Array
  n_finite: jax.Array
  start_cost: jax.Array
  projected_gradient_norm: jax.Array


class Solution(NamedTuple):
  """A solved problem.

  Attributes:
    control_weights: `(U,)` best `v*`.
    cost: `()` `J(v*)`.
    term_values: `(L,)` raw term values `T_l(v*)` (integrals in channel units^2).
    term_costs: `(L,)` weighted contributions `alpha_l T_l(v*) / s_l` (they sum to ``cost``).
    candidate_starts: `(K, U)` where each candidate started.
    candidate_weights: `(K, U)` where each ended.
    candidate_costs: `(K,)` their final costs (inf where non-finite).
    stats: ``SolverStats``.
    reference_cost: `()` `J(v_ref)` of the reference control weights `v_ref`: the posterior mean
      `mu_u` clipped into the box, the un-optimised (reactive IP's) control, not projected
      onto a subspace or trust region. ``cost - reference_cost`` is the predicted change.
    reference_term_values: `(L,)` raw term values `T_l(v_ref)`.
  """

  control_weights: jax.Array
  cost: jax.Array
  term_values: jax.Array
  term_costs: jax.Array
  candidate_starts: jax.Array
  candidate_weights: jax.Array
  candidate_costs: jax.Array
  stats: SolverStats
  reference_cost: jax.Array
  reference_term_values: jax.Array


def _optimizer(name: str) -> optax.GradientTransformation:
  maker = getattr(optax, name)
  if name in ("adam", "nadam", "amsgrad", "adabelief", "yogi"):
    kwargs = dict(eps_root=_EPS_ROOT) if name != "yogi" else {}
    return maker(learning_rate=1.0, **kwargs)
  return maker(learning_rate=1.0)


_SUBSPACE_ROUNDS = 4  # alternating projections subspace -> box per feasibility step


def _feasible(problem: Problem, v):
  """``v`` (..., U) into the box; with ``problem.directions`` and / or ``problem.trust``, first
  alternately onto the subspace through ``control_mean``, the trust region's ellipsoid and the
  box, ending in the box (with a trust region: pulled radially into the ellipsoid, then
  clipped into the box, which moves it by rounding only)."""
  lo, hi = problem.lower, problem.upper
  b, trust = problem.directions, problem.trust
  if b is None and trust is None:
    return projection_box(v, lo, hi)
  a = problem.control_mean
  for _ in range(_SUBSPACE_ROUNDS):
    if b is not None:
      v = a + (v - a) @ b @ b.T
    if trust is not None:
      v = project_ellipsoid(trust, v)
    v = jnp.clip(v, lo, hi)
  if trust is not None:
    v = jnp.clip(shrink_into_ellipsoid(trust, v), lo, hi)
  return v


def candidate_starts(problem: Problem, n_candidates: int, key: jax.Array) -> jax.Array:
  """`(K, U)` starts: the problem's own starts, then uniform points in the box; projected
  (onto the control subspace too, where there is one)."""
  lo, hi = problem.lower, problem.upper
  s = problem.starts.shape[0]
  n_rand = max(n_candidates - s, 0)
  rand = lo + (hi - lo) * jax.random.uniform(key, (n_rand, lo.shape[0]), lo.dtype)
  starts = jnp.concatenate([problem.starts, rand])[:n_candidates]
  return _feasible(problem, starts)


def term_values(problem: Problem, config: MPCConfig, v) -> jax.Array:
  """`(L,)` raw term values `T_l(v)` (quadratic forms plus quadrature of user terms)."""
  vals = costs_lib.evaluate_quadratic(problem.terms, v)
  if config.cost.user_terms:
    traj = problem.node_offset + problem.node_gain @ v
    vals = vals + costs_lib.user_term_values(config.cost, traj, problem.nodes, problem.node_weights)
  return vals


# ---- the accelerated projected gradient (optimizer "fista") -----------------------------

_POLISH_STEPS = 4  # active-set Newton steps after the FISTA iterations
_POWER_STEPS = 16  # power iterations of the step size's spectral radius
_POWER_MARGIN = 1.25  # on the power iteration's estimate (which is from below)


class ScaledBoxQP(NamedTuple):
  """A box QP `v^T H v + 2 g^T v` on `[lo, hi]` in the scaled coordinates the solver runs in.

  With `z = (v - lo) / s` (`s` the box widths), `D = diag(S H S)` (floored) and `y = D^{1/2} z`
  the problem is `min y^T A y + 2 b^T y` on `0 <= y <= ub`, with

      A = D^{-1/2} S H S D^{-1/2} / lam,   b = D^{-1/2} S (H lo + g) / lam,   ub = diag(D)^{1/2},

  `lam = max |eig(D^{-1/2} S H S D^{-1/2})|`: `A` has unit-order entries, its diagonal is at most
  1 and its spectrum lies in [-1, 1], so the gradient's Lipschitz constant is 2 and the step is
  1/2 (`y - (A y + b)`), in any units and in float32 (`lam` is estimated from above, so the
  spectrum lies within [-1, 1]).

  Attributes:
    hessian: `(U, U)` `A`.
    linear: `(U,)` `b`.
    upper: `(U,)` `ub` (the lower bound is 0).
    scale: `(U,)` `s D^{-1/2}`: `v = lo + scale * y`.
    free: `(U,)` bool, False where `lo == hi` (held at the bound).
  """

  hessian: jax.Array
  linear: jax.Array
  upper: jax.Array
  scale: jax.Array
  free: jax.Array


def _spectral_radius(a, iterations: int = _POWER_STEPS):
  """An upper estimate of `max |eig(a)|` of a small symmetric `a`: the Rayleigh quotient of
  ``iterations`` power steps times ``_POWER_MARGIN``, capped by Gershgorin's bound (no LAPACK
  call: on a CPU an eigenvalue routine costs more than the whole solve)."""
  n = a.shape[0]
  x = 1.0 + 0.5 * jnp.cos(jnp.arange(n, dtype=a.dtype) * 2.3)  # no eigenvector's orthogonal
  tiny = jnp.finfo(a.dtype).tiny

  def power(_, x):
    y = a @ x
    return y / jnp.maximum(jnp.max(jnp.abs(y)), tiny)

  x = jax.lax.fori_loop(0, iterations, power, x)
  y = a @ x
  rayleigh = jnp.sqrt(jnp.maximum(y @ y, tiny) / jnp.maximum(x @ x, tiny))  # |lam| for a^2's
  gershgorin = jnp.max(jnp.sum(jnp.abs(a), axis=1))
  return jnp.maximum(jnp.minimum(_POWER_MARGIN * rayleigh, gershgorin), tiny)


def _face_solve(m, rhs):
  """`m^{-1} rhs` for a small symmetric positive-definite `m`: Gauss-Jordan elimination without
  pivoting in a rolled loop (no LAPACK call). A non-positive pivot (an indefinite or singular
  face) gives a finite but meaningless result, which the caller's cost test rejects."""
  n = m.shape[0]
  tiny = jnp.finfo(m.dtype).tiny
  aug = jnp.concatenate([m, rhs[:, None]], axis=1)
  index = jnp.arange(n)

  def eliminate(k, aug):
    pivot = aug[k, k]
    pivot = jnp.where(pivot > tiny, pivot, 1.0)
    row = aug[k] / pivot
    col = jnp.where(index == k, 0.0, aug[:, k])
    return (aug - col[:, None] * row[None, :]).at[k].set(row)

  return jax.lax.fori_loop(0, n, eliminate, aug)[:, n]


def scale_box_qp(h, g, lower, upper) -> ScaledBoxQP:
  """``ScaledBoxQP`` of `min v^T H v + 2 g^T v` on `[lower, upper]` (Jacobi scaling of the
  box-normalised problem; the spectral radius from ``_spectral_radius``)."""
  span = upper - lower
  free = span > 0
  h = 0.5 * (h + h.T)
  hz = span[:, None] * h * span[None, :]
  gz = span * (h @ lower + g)
  d = jnp.diag(hz)
  tiny = jnp.finfo(hz.dtype).tiny
  top = jnp.maximum(jnp.max(jnp.abs(d)), tiny)
  # no curvature along a weight (fixed, or zero gain): unit scale there, as for a typical weight
  d = jnp.where(d > jnp.finfo(hz.dtype).eps * top, d, top)
  r = jax.lax.rsqrt(d)
  a = r[:, None] * hz * r[None, :]
  a = 0.5 * (a + a.T)
  lam = _spectral_radius(a)
  ub = jnp.where(free, jnp.sqrt(d), 0.0)
  return ScaledBoxQP(a / lam, r * gz / lam, ub, span * r, free)


def box_qp_fista(qp: ScaledBoxQP, y0, iterations: int, unroll: int = 1):
  """Minimise `y^T A y + 2 b^T y` on `[0, ub]` from `y0` `(U,)` by FISTA (then, in the solver,
  ``box_qp_polish``).

  FISTA (Beck & Teboulle 2009) with step 1/L (`L = 2`, see ``ScaledBoxQP``) and adaptive gradient
  restart (O'Donoghue & Candes 2015; the momentum resets when it points uphill, which also makes
  the iteration robust on an indefinite `A`):

      x_{k+1} = clip(w_k - (A w_k + b), 0, ub),   t_{k+1} = (1 + sqrt(1 + 4 t_k^2)) / 2,
      w_{k+1} = x_{k+1} + (t_k - 1) / t_{k+1} (x_{k+1} - x_k)   (w = x, t = 1 on restart),

  for a fixed number of iterations (``lax.scan``: differentiable, uniform under ``vmap``).
  """
  a, b, ub = qp.hessian, qp.linear, qp.upper

  def body(carry, _):
    x, w, t = carry
    x_new = jnp.clip(w - (a @ w + b), 0.0, ub)
    t_new = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * t * t))
    restart = jnp.dot(w - x_new, x_new - x) > 0
    w_new = jnp.where(restart, x_new, x_new + ((t - 1.0) / t_new) * (x_new - x))
    return (x_new, w_new, jnp.where(restart, jnp.ones_like(t), t_new)), None

  y0 = jnp.clip(y0, 0.0, ub)
  (y, _, _), _ = jax.lax.scan(
    body, (y0, y0, jnp.ones((), a.dtype)), None, length=iterations, unroll=unroll
  )
  return y


def box_qp_cost(qp: ScaledBoxQP, y):
  """`y^T A y + 2 b^T y` (the scaled problem's cost, without the constant)."""
  return y @ (qp.hessian @ y + 2 * qp.linear)


def box_qp_polish(qp: ScaledBoxQP, y, steps: int | None = None):
  """``steps`` (default ``_POLISH_STEPS``) active-set Newton steps from a feasible `y` of the
  scaled box QP.

  The weights at a bound whose gradient pushes outward are held there, the others solve
  `A_FF y_F = -(b_F + A_FH y_H)` (``_face_solve``); of the face's minimiser clipped into the box
  and the longest step toward it that stays in the box (which holds the first bound it meets
  next time), the better is kept if it lowers the cost. Once the held set is the optimum's
  active set the step lands on the exact optimum (to rounding); a step never raises the cost.
  """
  a, b, ub = qp.hessian, qp.linear, qp.upper

  def newton(y, _):
    grad = a @ y + b
    free = qp.free & ~(((y <= 0) & (grad > 0)) | ((y >= ub) & (grad < 0)))
    held = jnp.where(free, 0.0, y)
    m = jnp.where(free[:, None] & free[None, :], a, 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
    rhs = jnp.where(free, -(b + a @ held), y)
    d = _face_solve(m, rhs) - y
    dist = jnp.where(d > 0, ub - y, -y)
    moving = d != 0
    room = jnp.where(moving, dist / jnp.where(moving, d, 1.0), 1.0)
    step = jnp.clip(jnp.min(room), 0.0, 1.0)
    for y_new in (jnp.clip(y + d, 0.0, ub), jnp.clip(y + step * d, 0.0, ub)):
      better = box_qp_cost(qp, y_new) < box_qp_cost(qp, y)  # False where non-finite, too
      y = jnp.where(better, y_new, y)
    return y, None

  # a rolled loop: on a CPU, XLA runs a loop's body faster than the same ops unrolled
  y, _ = jax.lax.scan(newton, y, None, length=_POLISH_STEPS if steps is None else steps)
  return y


def _general_fista(problem: Problem, h, g, v0, iterations: int, unroll: int):
  """FISTA with restart where the feasible set is not a box (a control subspace and / or a trust
  region): each iterate is made feasible by ``_feasible``; no Jacobi scaling and no polish. The
  steps are taken in the box-normalised coordinates, or along the subspace's directions `B`
  (`v = mu_u + B y`), with step 1/L, `L = 2 max |eig|` of the Hessian in those coordinates."""
  span = problem.upper - problem.lower
  b = problem.directions
  h = 0.5 * (h + h.T)
  hm = span[:, None] * h * span[None, :] if b is None else b.T @ h @ b
  step = 0.5 / _spectral_radius(hm)

  def move(w):  # a gradient step from w, made feasible
    grad = 2 * (h @ w + g)
    d = span * span * grad if b is None else b @ (b.T @ grad)
    return _feasible(problem, w - step * d)

  def body(carry, _):
    x, w, t = carry
    x_new = move(w)
    t_new = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * t * t))
    restart = jnp.dot(w - x_new, x_new - x) > 0
    w_new = jnp.where(restart, x_new, x_new + ((t - 1.0) / t_new) * (x_new - x))
    return (x_new, w_new, jnp.where(restart, jnp.ones_like(t), t_new)), None

  (v, _, _), _ = jax.lax.scan(
    body, (v0, v0, jnp.ones((), v0.dtype)), None, length=iterations, unroll=unroll
  )
  return v


def weighted_quadratic(problem: Problem, params: MPCParams):
  """`(H, g, c)` of the built-in terms' weighted sum, `J(v) = v^T H v + 2 g^T v + c` (each term
  weighted by ``cost_weights / term_scales``; user terms are not included)."""
  coef = params.cost_weights / params.term_scales
  t = problem.terms
  return jnp.einsum("l,luv->uv", coef, t.hessian), coef @ t.linear, coef @ t.constant


def solve_problem(
  problem: Problem,
  config: MPCConfig,
  params: MPCParams,
  key: jax.Array,
  warm_start: jax.Array | None = None,
) -> Solution:
  """Projected gradient from `K` starts (vmapped), `T` iterations each (``lax.scan``).

  With ``config.optimizer == "fista"`` and a quadratic cost (no user terms) every candidate runs
  ``box_qp_fista`` on the Jacobi-scaled problem (``scale_box_qp``; with a control subspace or a
  trust region ``_general_fista``); otherwise the optax optimiser's projected steps.

  Args:
    problem: from ``prepare`` (or ``quadratic_problem``).
    config: static settings (K, T, optimiser).
    params: traced numbers (cost weights and scales, learning-rate schedule).
    key: PRNG key of the random starts.
    warm_start: `(U,)` or None: replaces the first candidate start (e.g. the previous tick's
      `v*`: the weights are over the absolute phase of the cycle, so the previous solution is
      already aligned with the moved horizon).

  Returns:
    ``Solution`` (differentiable in ``params``: the scan is unrolled by autodiff).
  """
  n_terms = problem.terms.constant.shape[0]
  if params.cost_weights.shape != (n_terms,) or params.term_scales.shape != (n_terms,):
    raise ValueError(
      f"cost_weights/term_scales: expected shape ({n_terms},) (one per term), "
      f"got {params.cost_weights.shape} / {params.term_scales.shape}"
    )
  if config.cost.user_terms and n_terms != config.cost.n_terms:
    raise ValueError(f"problem has {n_terms} terms but config.cost has {config.cost.n_terms}")
  coef = params.cost_weights / params.term_scales
  # The weighted quadratic, formed once outside the loop.
  h, g, c = weighted_quadratic(problem, params)
  h = 0.5 * (h + h.T)
  has_user = bool(config.cost.user_terms)

  def objective(v):
    j = v @ h @ v + 2 * g @ v + c
    if has_user:
      traj = problem.node_offset + problem.node_gain @ v
      j = j + coef @ costs_lib.user_term_values(
        config.cost, traj, problem.nodes, problem.node_weights
      )
    return j

  lo, hi = problem.lower, problem.upper
  span = hi - lo
  opt = _optimizer("adam" if config.optimizer == "fista" else config.optimizer)
  n_iter = config.iterations
  frac = jnp.arange(n_iter, dtype=lo.dtype) / max(n_iter - 1, 1)
  rates = params.learning_rate * params.final_learning_rate**frac
  if has_user:
    grad = jax.grad(objective)
  else:  # the quadratic's gradient in closed form: one matvec per iteration (h symmetric)
    grad = lambda v: 2 * (h @ v + g)

  b = problem.directions
  if problem.trust is None:
    project = lambda v: projection_box(v, lo, hi)
  else:
    project = lambda v: _feasible(problem, v)

  def run(v0):
    def body(carry, rate):
      v, s = carry
      d, s = opt.update(grad(v) * span, s, v)  # a step in z = (v - lo) / span
      return (project(v + rate * span * d), s), None

    (v, _), _ = jax.lax.scan(body, (v0, opt.init(v0)), rates, unroll=config.unroll)
    return v

  if b is not None:  # the optimiser runs in the subspace's coordinates y = B^T (v - mu_u)
    anchor = problem.control_mean
    yspan = jnp.sqrt(jnp.sum((b * span[:, None]) ** 2, axis=0))  # the box's width along B

    def run(v0):  # noqa: F811
      def body(carry, rate):
        v, s = carry
        y = (v - anchor) @ b
        d, s = opt.update((grad(v) @ b) * yspan, s, y)
        return (_feasible(problem, anchor + (y + rate * yspan * d) @ b.T), s), None

      y0 = (v0 - anchor) @ b
      (v, _), _ = jax.lax.scan(body, (v0, opt.init(y0)), rates, unroll=config.unroll)
      return v

  if warm_start is not None:
    problem = problem._replace(starts=problem.starts.at[0].set(jnp.asarray(warm_start, lo.dtype)))
  starts = candidate_starts(problem, config.n_candidates, key)
  if config.optimizer == "fista" and not has_user:
    if b is None and problem.trust is None:
      qp = scale_box_qp(h, g, lo, hi)
      y0 = jnp.where(qp.free, (starts - lo) / jnp.where(qp.free, qp.scale, 1.0), 0.0)
      ys = jax.vmap(lambda y: box_qp_fista(qp, y, config.iterations, config.unroll))(y0)
      # One polish, of the best candidate: every candidate of a convex problem ends near the
      # one optimum, and the polish makes that candidate exact.
      scaled_costs = jax.vmap(lambda y: box_qp_cost(qp, y))(ys)
      lead = jnp.argmin(jnp.where(jnp.isfinite(scaled_costs), scaled_costs, jnp.inf))
      ys = ys.at[lead].set(box_qp_polish(qp, ys[lead]))
      finals = jnp.clip(lo + qp.scale * ys, lo, hi)
    else:
      finals = jax.vmap(
        lambda v: _general_fista(problem, h, g, v, config.iterations, config.unroll)
      )(starts)
  else:
    finals = jax.vmap(run)(starts)
  final_costs = jax.vmap(objective)(finals)
  finite = jnp.isfinite(final_costs)
  final_costs = jnp.where(finite, final_costs, jnp.inf)
  best = jnp.argmin(final_costs)
  ok = jnp.any(finite)
  fallback = _feasible(problem, problem.starts[0])
  v_best = jnp.where(ok, finals[best], fallback)
  vals = term_values(problem, config, v_best)
  contrib = coef * vals
  gv = grad(jax.lax.stop_gradient(v_best))
  if b is not None:  # stationarity within the subspace
    gv = gv @ b @ b.T
  gz = gv * span
  z = jnp.where(span > 0, (v_best - lo) / jnp.where(span > 0, span, 1.0), 0.0)
  if problem.trust is None:
    pg = jnp.where(span > 0, jnp.clip(z - gz, 0.0, 1.0) - z, 0.0)
  else:  # the step's projection onto the whole feasible set, in box-normalised units
    moved = _feasible(problem, v_best - span * gz) - v_best
    pg = jnp.where(span > 0, moved / jnp.where(span > 0, span, 1.0), 0.0)
  stats = SolverStats(
    status=jnp.where(ok, STATUS_OK, STATUS_FALLBACK).astype(jnp.int32),
    best_index=best.astype(jnp.int32),
    n_finite=finite.sum().astype(jnp.int32),
    start_cost=objective(starts[best]),
    projected_gradient_norm=jax.lax.stop_gradient(jnp.linalg.norm(pg)),
  )
  v_ref = projection_box(problem.control_mean, lo, hi)
  return Solution(
    v_best,
    objective(v_best),
    vals,
    contrib,
    starts,
    finals,
    final_costs,
    stats,
    objective(v_ref),
    term_values(problem, config, v_ref),
  )


# ---- the full MPC step ------------------------------------------------------------------


class MPCResult(NamedTuple):
  """One MPC solve from a filter state.

  Attributes:
    control_weights: `(U,)` best control weights `v*` (control channels stacked).
    command: `(C,)` `Phi_u(phi)^T v*` per control channel, clipped into the command range the
      box implies at `phi`: `[sum_b min(Phi_b lo_b, Phi_b hi_b), sum_b max(...)]` (for the
      non-negative Gaussian / von Mises bases that is `[Phi^T lo, Phi^T hi]`, so the clip only
      removes rounding; controllers clip again to the trained command range).
    cost: `()` `J(v*)`.
    term_values: `(L,)` raw term values at `v*`.
    term_costs: `(L,)` weighted contributions (sum = ``cost``).
    phase: `()` the phase `phi` the horizons start at.
    grid_phases: `(G,)` phases of ``trajectories`` over `[phi, phi + H_x]` (wrapped).
    trajectories: `(G, D)` every channel predicted under `v*` (control channels are
      `Phi^T v*` itself).
    candidate_starts: `(K, U)`.
    candidate_weights: `(K, U)` every candidate's final weights (the paper's Fig. 4).
    candidate_costs: `(K,)` their costs.
    stats: ``SolverStats``.
    reference_cost: `()` `J(v_ref)`, `v_ref` the box-clipped posterior mean control weights
      (``Solution.reference_cost``); ``cost - reference_cost`` is the predicted change.
    reference_term_values: `(L,)` raw term values at `v_ref`.
  """

  control_weights: jax.Array
  command: jax.Array
  cost: jax.Array
  term_values: jax.Array
  term_costs: jax.Array
  phase: jax.Array
  grid_phases: jax.Array
  trajectories: jax.Array
  candidate_starts: jax.Array
  candidate_weights: jax.Array
  candidate_costs: jax.Array
  stats: SolverStats
  reference_cost: jax.Array
  reference_term_values: jax.Array


def predicted_weights(problem: Problem, control_weights) -> jax.Array:
  """`(W,)` stacked weights of every channel predicted under control weights `v`."""
  return problem.offset + problem.gain @ control_weights


def trajectories(model: IPModel, problem: Problem, control_weights, phases) -> jax.Array:
  """`(G, D)` every channel at absolute `phases` (wrapped / clipped) under control weights `v`
  (vmap over `v` for the candidates of the paper's Fig. 4)."""
  phases = costs_lib.shift_phase(jnp.asarray(phases), 0.0, model.layout.cyclic)
  return model.trajectory(predicted_weights(problem, control_weights), phases)


def command(model: IPModel, config: MPCConfig, control_weights, phase, lower=None, upper=None):
  """`(C,)` `Phi_u(phi)^T v` per control channel, optionally clipped into the box-implied range.

  With `lower` / `upper` (the control weight bounds), the command is clipped to
  `[sum_b min(Phi_b lo_b, Phi_b hi_b), sum_b max(Phi_b lo_b, Phi_b hi_b)]`.
  """
  n_c = len(config.cost.control)
  b = model.layout.n_basis
  f = model.basis(phase)  # (B,)
  v = control_weights.reshape(n_c, b)
  out = v @ f
  if lower is not None:
    lo, hi = (f * lower.reshape(n_c, b)), (f * upper.reshape(n_c, b))
    out = jnp.clip(out, jnp.minimum(lo, hi).sum(-1), jnp.maximum(lo, hi).sum(-1))
  return out


def solve(
  model: IPModel,
  state: enkf.FilterState,
  config: MPCConfig,
  params: MPCParams,
  key: jax.Array,
  warm_start: jax.Array | None = None,
) -> MPCResult:
  """One receding-horizon MPC solve from the filter's posterior (pure, jittable, vmappable).

  Args:
    model: the fitted IP.
    state: the filter state after the latest update.
    config: static settings.
    params: traced numbers.
    key: PRNG key of the random candidate starts.
    warm_start: `(U,)` or None: the first candidate's start instead of the posterior mean
      (``solve_problem``), e.g. the previous tick's ``control_weights``.

  Returns:
    ``MPCResult``.
  """
  problem = prepare(model, state, config, params)
  sol = solve_problem(problem, config, params, key, warm_start)
  grid = costs_lib.shift_phase(
    problem.phase
    + params.signal_horizon * jnp.linspace(0.0, 1.0, config.grid_size, dtype=problem.phase.dtype),
    0.0,
    model.layout.cyclic,
  )
  traj = trajectories(model, problem, sol.control_weights, grid)
  cmd = command(model, config, sol.control_weights, problem.phase, problem.lower, problem.upper)
  return MPCResult(
    sol.control_weights,
    cmd,
    sol.cost,
    sol.term_values,
    sol.term_costs,
    problem.phase,
    grid,
    traj,
    sol.candidate_starts,
    sol.candidate_weights,
    sol.candidate_costs,
    sol.stats,
    sol.reference_cost,
    sol.reference_term_values,
  )


def term_dict(config: MPCConfig, values) -> dict[str, jax.Array]:
  """`{term name: value}` of a per-term array (``term_values`` / ``term_costs``)."""
  return costs_lib.as_dict(config.cost, values)
