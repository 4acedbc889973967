"""Named, weighted, differentiable MPC cost terms over the predicted trajectories.

The MPC (``mpipjax.mpc``) predicts the stacked weights of every channel as an affine function of
the candidate control weights `v` (`U` numbers),

    w(v) = c + P v,      y_d(phi; v) = Phi(phi)^T w_d(v),

so every built-in term below is a quadratic in `v`,

    T_l(v) = v^T H_l v + 2 g_l^T v + c_l,

and the cost is a weighted sum of terms (the mujoco_playground reward-terms pattern: a dict of
named terms times named scales, logged per term),

    J(v) = sum_l (alpha_l / s_l) T_l(v),

with `alpha_l` the cost weight of term `l` and `s_l` its normalising scale (both traced, in
``MPCParams``). Built-in terms, over the signal horizon `[phi, phi + H_x]` unless stated:

* ``knee_force_reduction``:   `sum_{c in knee} ∫ y_c^2`          (closed form, Gram matrix),
* ``muscle_force_reduction``: `sum_{c in muscle} ∫ y_c^2`        (closed form),
* ``knee_force_increase``:    `-sum_{c in knee} ∫ y_c^2`         (maximise; the box bounds it),
* ``ankle_symmetry``:         `∫ (a_p(phi) - a_i(phi + 1/2))^2`  (Gauss–Legendre quadrature),
* ``control_change``:         `∫_{[phi, phi + H_u]} (Phi_u^T (v - mu_u))^2` (closed form; `mu_u`
  is the posterior mean of the control weights: the reactive IP's control),
* ``control_mahalanobis``:    `(v - mu_c)^T Sigma_c'^{-1} (v - mu_c)`, the squared Mahalanobis
  distance of the control weights from the demonstrated ones (``control_prior``: `mu_c`,
  `Sigma_c` the IP prior's mean and covariance of the control weights, `Sigma_c'` regularised);
  no horizon: it keeps the command where the data are,

and user-defined terms `fn(trajectories (Q, D), phases (Q,)) -> (Q,)`, integrated by quadrature
over the signal horizon: `∫ fn dphi ≈ sum_q omega_q fn_q`. Closed-form terms use
``Basis.horizon_gram``: `∫ (a + B v)^T Phi Phi^T (a + B v) = (a + B v)^T G (a + B v)`.

A cost is a dict `{term name: weight}`; internally it is a fixed-order vector (``term_names``),
so an ablation is a batch of weight vectors and one `vmap`. A term whose channels are not
configured (e.g. ``ankle_symmetry`` without an intact ankle) is *unavailable*: it evaluates to 0
and naming it in a cost dict is an error.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax.basis import Basis, composite_gauss_legendre
from mpipjax.config import CostSection
from mpipjax.primitives import ChannelLayout, IPModel

KNEE_FORCE_REDUCTION = "knee_force_reduction"
MUSCLE_FORCE_REDUCTION = "muscle_force_reduction"
KNEE_FORCE_INCREASE = "knee_force_increase"
ANKLE_SYMMETRY = "ankle_symmetry"
CONTROL_CHANGE = "control_change"
CONTROL_MAHALANOBIS = "control_mahalanobis"
BUILTIN_TERMS = (
  KNEE_FORCE_REDUCTION,
  MUSCLE_FORCE_REDUCTION,
  KNEE_FORCE_INCREASE,
  ANKLE_SYMMETRY,
  CONTROL_CHANGE,
  CONTROL_MAHALANOBIS,
)


class UserTerm(NamedTuple):
  """A user-defined cost term, integrated over the signal horizon by quadrature.

  Attributes:
    name: term name (must not clash with a built-in term).
    fn: `fn(trajectories (Q, D), phases (Q,)) -> (Q,)`, the integrand at the quadrature nodes;
      `trajectories` holds every channel (model channel order) predicted under the candidate
      control, `phases` are the nodes' phases (wrapped into [0, 1) for cyclic models). Must be
      a pure, differentiable JAX function.
  """

  name: str
  fn: Callable[[jax.Array, jax.Array], jax.Array]


def _names(value, what: str) -> tuple[str, ...]:
  if value is None:
    return ()
  if isinstance(value, str):
    return (value,)
  out = tuple(value)
  if not all(isinstance(v, str) and v for v in out):
    raise ValueError(f"{what}: expected channel names (strings), got {value!r}")
  return out


@dataclasses.dataclass(frozen=True)
class CostConfig:
  """Static choice of channels per term (names; resolved against a model by ``resolve``).

  Attributes:
    knee_channels: channel(s) of the knee-force terms (reduction and increase).
    muscle_channels: channel(s) of the muscle-force term.
    prosthesis_ankle: prosthesis ankle angle channel of the symmetry term, or None.
    intact_ankle: intact ankle angle channel of the symmetry term, or None (then the symmetry
      term is unavailable).
    control: the control channel(s) the MPC optimises; their weights are `v`.
    symmetry_shift: phase shift of the intact ankle (half a cycle).
    user_terms: extra ``UserTerm``s, after the built-in terms in the term order.
  """

  knee_channels: tuple[str, ...] = CostSection.knee_channels
  muscle_channels: tuple[str, ...] = CostSection.muscle_channels
  prosthesis_ankle: str | None = CostSection.prosthesis_ankle
  intact_ankle: str | None = CostSection.intact_ankle
  control: tuple[str, ...] = CostSection.control
  symmetry_shift: float = CostSection.symmetry_shift
  user_terms: tuple[UserTerm, ...] = ()

  def __post_init__(self):
    object.__setattr__(self, "knee_channels", _names(self.knee_channels, "knee_channels"))
    object.__setattr__(self, "muscle_channels", _names(self.muscle_channels, "muscle_channels"))
    object.__setattr__(self, "control", _names(self.control, "control"))
    if not self.control:
      raise ValueError("control: expected at least one control channel name, got none")
    for what in ("prosthesis_ankle", "intact_ankle"):
      v = getattr(self, what)
      if v is not None and not (isinstance(v, str) and v):
        raise ValueError(f"{what}: expected a channel name or None, got {v!r}")
    if not np.isfinite(self.symmetry_shift):
      raise ValueError(
        f"symmetry_shift: expected a finite phase shift, got {self.symmetry_shift!r}"
      )
    terms = tuple(UserTerm(*t) for t in self.user_terms)
    seen = set(BUILTIN_TERMS)
    for t in terms:
      if not isinstance(t.name, str) or not t.name:
        raise ValueError(f"user_terms: names must be non-empty strings, got {t.name!r}")
      if t.name in seen:
        raise ValueError(f"user_terms: duplicate or built-in term name {t.name!r}")
      if not callable(t.fn):
        raise ValueError(f"user_terms: term {t.name!r} needs a callable fn, got {t.fn!r}")
      seen.add(t.name)
    object.__setattr__(self, "user_terms", terms)

  @property
  def term_names(self) -> tuple[str, ...]:
    """All terms in their fixed order: the built-in ones, then the user terms."""
    return BUILTIN_TERMS + tuple(t.name for t in self.user_terms)

  @property
  def n_terms(self) -> int:
    return len(self.term_names)

  def available(self, name: str) -> bool:
    """Whether term `name` has the channels it needs configured."""
    if name in (KNEE_FORCE_REDUCTION, KNEE_FORCE_INCREASE):
      return bool(self.knee_channels)
    if name == MUSCLE_FORCE_REDUCTION:
      return bool(self.muscle_channels)
    if name == ANKLE_SYMMETRY:
      return self.prosthesis_ankle is not None and self.intact_ankle is not None
    return name in self.term_names


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class ResolvedChannels:
  """Channel indices of every term in one model's layout (static)."""

  knee: tuple[int, ...]
  muscle: tuple[int, ...]
  prosthesis_ankle: int | None
  intact_ankle: int | None
  control: tuple[int, ...]


def resolve(config: CostConfig, layout: ChannelLayout) -> ResolvedChannels:
  """Indices of the configured channels; ValueError naming the field and the valid channels."""
  names = list(layout.names)

  def find(name, what):
    if name not in layout.names:
      raise ValueError(f"{what}: unknown channel {name!r}; valid channels: {names}")
    return layout.names.index(name)

  control = tuple(find(n, "control") for n in config.control)
  valid_control = [layout.names[i] for i in layout.channels("control")]
  for n, i in zip(config.control, control):
    if layout.groups[i] != "control":
      raise ValueError(
        f"control: channel {n!r} is in group {layout.groups[i]!r}, not 'control'; "
        f"control channels of this model: {valid_control}"
      )
  if len(set(control)) != len(control):
    raise ValueError(f"control: duplicate channel in {list(config.control)}")
  knee = tuple(find(n, "knee_channels") for n in config.knee_channels)
  muscle = tuple(find(n, "muscle_channels") for n in config.muscle_channels)
  pros = (
    None if config.prosthesis_ankle is None else find(config.prosthesis_ankle, "prosthesis_ankle")
  )
  intact = None if config.intact_ankle is None else find(config.intact_ankle, "intact_ankle")
  return ResolvedChannels(knee, muscle, pros, intact, control)


def weight_vector(config: CostConfig, cost: Mapping[str, float] | None, dtype=None) -> jax.Array:
  """The fixed-order `(L,)` cost-weight vector of a cost dict (missing terms get 0).

  Raises:
    ValueError: an unknown term name (the message lists the valid ones), a term whose channels
      are not configured, or a non-finite weight.
  """
  cost = {} if cost is None else dict(cost)
  names = config.term_names
  unknown = sorted(set(cost) - set(names))
  if unknown:
    raise ValueError(f"cost: unknown term(s) {unknown}; valid terms: {list(names)}")
  for name, w in cost.items():
    if not config.available(name):
      raise ValueError(
        f"cost: term {name!r} is unavailable with this CostConfig (its channels "
        f"are not configured; e.g. ankle_symmetry needs intact_ankle)"
      )
    if not np.isfinite(w):
      raise ValueError(f"cost: weight of {name!r} must be finite, got {w!r}")
  dtype = dtype or jnp.asarray(0.0).dtype
  return jnp.asarray([float(cost.get(n, 0.0)) for n in names], dtype)


def as_dict(config: CostConfig, values) -> dict[str, jax.Array]:
  """`{term name: values[..., l]}` of a fixed-order `(..., L)` array (e.g. per-term costs)."""
  values = jnp.asarray(values)
  if values.shape[-1] != config.n_terms:
    raise ValueError(
      f"values: expected a last axis of {config.n_terms} terms "
      f"{list(config.term_names)}, got shape {values.shape}"
    )
  return {n: values[..., i] for i, n in enumerate(config.term_names)}


# ---- quadrature -------------------------------------------------------------------------


def horizon_nodes(phase, length, cyclic: bool, order: int, panels: int):
  """Composite Gauss–Legendre nodes and weights over the horizon `[phase, phase + length]`.

  The horizon is split at phase 1 into `[phase, min(b, 1)]` and `[0, max(b - 1, 0)]` for cyclic
  models (the second piece is empty without a wrap); non-cyclic models stop at phase 1 (the
  second piece always has zero weight). Each piece gets `panels` panels of `order` nodes, so the
  shapes are fixed: `Q = 2 panels order`.

  Returns:
    `(phases (Q,), weights (Q,))`; phases wrapped into [0, 1] and `sum(weights) ∫`-exact for
    polynomials of degree `2 order - 1` per panel.
  """
  dtype = jnp.result_type(phase, length, float)
  x01, w01 = (jnp.asarray(v, dtype) for v in composite_gauss_legendre(order, panels))
  b = phase + length
  end1 = jnp.minimum(b, 1.0)
  end2 = jnp.maximum(b - 1.0, 0.0) if cyclic else jnp.zeros_like(b)
  len1 = jnp.maximum(end1 - phase, 0.0)
  nodes = jnp.concatenate([phase + len1 * x01, end2 * x01])
  weights = jnp.concatenate([len1 * w01, end2 * w01])
  return nodes, weights


def shift_phase(phases, shift, cyclic: bool):
  """`phases + shift`, wrapped into [0, 1) for cyclic models, clipped to [0, 1] otherwise."""
  p = phases + shift
  return jnp.mod(p, 1.0) if cyclic else jnp.clip(p, 0.0, 1.0)


# ---- the terms --------------------------------------------------------------------------


def control_prior_eigh(model: IPModel, control_index):
  """`(lam (U,), V (U, U))`: ascending eigenvalues and eigenvectors of the IP prior covariance of
  the control weights (``model.weight_cov`` restricted to `control_index`, symmetrised).

  A fitted model's covariance is a constant of any compiled tick: it is decomposed once, in NumPy
  while tracing (indexed as NumPy first: indexing the array inside a trace would stage the
  decomposition into every tick). A traced model (e.g. vmapped over models) is decomposed in JAX.
  """
  iu = np.asarray(control_index)
  if isinstance(model.weight_cov, jax.core.Tracer):
    cov = model.weight_cov[np.ix_(iu, iu)]
    return jnp.linalg.eigh(0.5 * (cov + cov.T))
  c = np.asarray(model.weight_cov)[np.ix_(iu, iu)]
  lam, vecs = np.linalg.eigh(0.5 * (c + c.T))
  dtype = model.weight_cov.dtype
  return jnp.asarray(lam, dtype), jnp.asarray(vecs, dtype)


def control_prior(model: IPModel, control_index, floor, ridge):
  """Mean `(U,)` and regularised precision `(U, U)` of the IP prior over the control weights.

  With `Sigma_c = V diag(lam) V^T` the prior covariance of the control weights (``model.
  weight_cov`` restricted to `control_index`) and `lam_max` its largest eigenvalue,

      lam'_i = max(lam_i, f lam_max) + r lam_max,     Sigma_c'^{-1} = V diag(1 / lam'_i) V^T,

  `f` = `floor` (a floor on the eigenvalues relative to the largest, in the principal basis) and
  `r` = `ridge` (`Sigma_c + r lam_max I`); both relative to `lam_max`, so they are unitless.
  With `f = r = 0` a singular `Sigma_c` is floored at the dtype's epsilon times `lam_max`.

  Args:
    model: the fitted IP.
    control_index: `(U,)` static indices of the control weights.
    floor: `f` in [0, 1] (traced).
    ridge: `r >= 0` (traced).

  Returns:
    `(mu_c (U,), precision (U, U))`.
  """
  iu = np.asarray(control_index)
  lam, vecs = control_prior_eigh(model, iu)
  dtype = model.weight_cov.dtype
  lam = jnp.maximum(lam, 0.0)
  tiny = jnp.finfo(dtype).tiny
  top = jnp.maximum(lam[-1], tiny)
  lam = jnp.maximum(lam, floor * top) + ridge * top
  lam = jnp.maximum(lam, jnp.finfo(dtype).eps * top)
  precision = (vecs / lam) @ vecs.T
  return model.weight_mean[iu], 0.5 * (precision + precision.T)


class QuadraticTerms(NamedTuple):
  """Every term as `T_l(v) = v^T H_l v + 2 g_l^T v + c_l` (zeros for user terms).

  Attributes:
    hessian: `(L, U, U)` symmetric `H_l`.
    linear: `(L, U)` `g_l`.
    constant: `(L,)` `c_l`.
  """

  hessian: jax.Array
  linear: jax.Array
  constant: jax.Array


def _channel_maps(layout: ChannelLayout, offset, gain):
  """Per-channel affine maps of the weights: `(D, B)` offsets and `(D, B, U)` gains."""
  d, b = layout.n_channels, layout.n_basis
  return offset.reshape(d, b), gain.reshape(d, b, gain.shape[-1])


def _gram_quadratic(gram, offsets, gains):
  """`sum_c (a_c + B_c v)^T G (a_c + B_c v)` as `(H, g, c)`; `offsets (C, B)`, `gains (C, B, U)`."""
  if offsets.shape[0] == 0:
    u = gains.shape[-1]
    z = jnp.zeros((), gram.dtype)
    return jnp.zeros((u, u), gram.dtype), jnp.zeros((u,), gram.dtype), z
  g_gain = jnp.einsum("ij,cju->ciu", gram, gains)
  hess = jnp.einsum("ciu,civ->uv", gains, g_gain)
  lin = jnp.einsum("ci,ciu->u", offsets, g_gain)
  const = jnp.einsum("ci,ij,cj->", offsets, gram, offsets)
  return 0.5 * (hess + hess.T), lin, const


def quadratic_terms(
  basis: Basis,
  layout: ChannelLayout,
  config: CostConfig,
  channels: ResolvedChannels,
  offset,
  gain,
  control_mean,
  phase,
  signal_horizon,
  control_horizon,
  nodes,
  node_weights,
  prior_control_mean=None,
  prior_control_precision=None,
) -> QuadraticTerms:
  """The quadratic forms of every term (built-in ones; user terms get zeros).

  Args:
    basis: the model's basis.
    layout: the model's channel layout.
    config: the cost config (term order).
    channels: ``resolve(config, layout)``.
    offset: `(W,)` `c` of the predicted weights `w(v) = c + P v`.
    gain: `(W, U)` `P`.
    control_mean: `(U,)` `mu_u`, reference of the control-change term.
    phase: current phase `phi`.
    signal_horizon: `H_x` in phase units, in (0, 1].
    control_horizon: `H_u` in phase units, in (0, 1].
    nodes: `(Q,)` quadrature phases over the signal horizon (``horizon_nodes``).
    node_weights: `(Q,)` their weights.
    prior_control_mean: `(U,)` `mu_c` of the Mahalanobis term (``control_prior``); None
      (with ``prior_control_precision``) gives that term zeros.
    prior_control_precision: `(U, U)` `Sigma_c'^{-1}`.

  Returns:
    ``QuadraticTerms`` with `L = config.n_terms` rows.
  """
  u = gain.shape[-1]
  dtype = gain.dtype
  offs, gains = _channel_maps(layout, offset, gain)
  gram_x = basis.horizon_gram(phase, signal_horizon, layout.cyclic)
  gram_u = basis.horizon_gram(phase, control_horizon, layout.cyclic)
  knee_i = np.asarray(channels.knee, np.int32)
  muscle_i = np.asarray(channels.muscle, np.int32)
  knee = _gram_quadratic(gram_x, offs[knee_i], gains[knee_i])
  muscle = _gram_quadratic(gram_x, offs[muscle_i], gains[muscle_i])
  # Control change: sum over control channels of (v_c - mu_c)^T G_u (v_c - mu_c).
  n_u = len(channels.control)
  h_u = jnp.kron(jnp.eye(n_u, dtype=dtype), gram_u)
  change = (h_u, -h_u @ control_mean, control_mean @ h_u @ control_mean)
  if channels.prosthesis_ankle is not None and channels.intact_ankle is not None:
    shifted = shift_phase(nodes, config.symmetry_shift, layout.cyclic)
    f_p, f_i = basis(nodes), basis(shifted)  # (Q, B)
    p, i = channels.prosthesis_ankle, channels.intact_ankle
    diff_gain = f_p @ gains[p] - f_i @ gains[i]  # (Q, U)
    diff_off = f_p @ offs[p] - f_i @ offs[i]  # (Q,)
    sym = (
      jnp.einsum("q,qu,qv->uv", node_weights, diff_gain, diff_gain),
      jnp.einsum("q,q,qu->u", node_weights, diff_off, diff_gain),
      jnp.sum(node_weights * diff_off**2),
    )
  else:
    sym = (jnp.zeros((u, u), dtype), jnp.zeros((u,), dtype), jnp.zeros((), dtype))
  zero = (jnp.zeros((u, u), dtype), jnp.zeros((u,), dtype), jnp.zeros((), dtype))
  mahalanobis = zero
  if prior_control_precision is not None:
    prec, mu_c = prior_control_precision, prior_control_mean
    mahalanobis = (prec, -prec @ mu_c, mu_c @ prec @ mu_c)
  built = {
    KNEE_FORCE_REDUCTION: knee,
    MUSCLE_FORCE_REDUCTION: muscle,
    KNEE_FORCE_INCREASE: tuple(-x for x in knee),
    ANKLE_SYMMETRY: sym,
    CONTROL_CHANGE: change,
    CONTROL_MAHALANOBIS: mahalanobis,
  }
  rows = [built.get(n, zero) for n in config.term_names]
  return QuadraticTerms(
    jnp.stack([r[0] for r in rows]),
    jnp.stack([r[1] for r in rows]),
    jnp.stack([jnp.asarray(r[2], dtype) for r in rows]),
  )


def evaluate_quadratic(terms: QuadraticTerms, v) -> jax.Array:
  """`(L,)` term values `v^T H_l v + 2 g_l^T v + c_l`."""
  return jnp.einsum("u,luv,v->l", v, terms.hessian, v) + 2 * terms.linear @ v + terms.constant


def user_term_values(config: CostConfig, trajectories, phases, weights) -> jax.Array:
  """`(L,)` quadrature integrals of the user terms (zeros at the built-in terms' positions).

  Args:
    config: the cost config.
    trajectories: `(Q, D)` every channel at the quadrature nodes.
    phases: `(Q,)` the nodes.
    weights: `(Q,)` the quadrature weights.
  """
  n_builtin = len(BUILTIN_TERMS)
  vals = [jnp.zeros((), trajectories.dtype)] * n_builtin
  for t in config.user_terms:
    f = jnp.asarray(t.fn(trajectories, phases))
    if f.shape != phases.shape:
      raise ValueError(
        f"user term {t.name!r}: fn must return shape {phases.shape} (one value "
        f"per quadrature node), got {f.shape}"
      )
    vals.append(jnp.sum(weights * f))
  return jnp.stack(vals)


def term_scales(model: IPModel, config: CostConfig, grid: int = 200) -> jax.Array:
  """Default normalising scales `s_l` of every term, from the IP prior (state independent).

  Force terms are divided by the prior mean square of their channels over a cycle,
  `E_phi E_w[y^2] = mean_phi (Phi^T mu)^2 + Phi^T Sigma Phi` (summed over the term's channels),
  the symmetry term and the control change by the prior variance over a cycle of the
  prosthesis ankle and the control channels, `mean_phi Phi^T Sigma Phi`; the Mahalanobis term
  by the number `U` of control weights (its prior mean `E[(w_u - mu_c)^T Sigma_c^{-1}
  (w_u - mu_c)] = U` unregularised; it has no horizon); user terms get 1. So a weight of 1
  means "one prior mean square per unit phase" (one prior-typical distance for the
  Mahalanobis term), and weights of terms in different units are comparable. Pass all ones in ``MPCParams.term_scales`` for raw terms.
  """
  ch = resolve(config, model.layout)
  phi = jnp.linspace(0.0, 1.0, grid, endpoint=not model.layout.cyclic)
  f = model.basis(phi)  # (G, B)
  b = model.layout.n_basis
  mu = model.weight_mean.reshape(-1, b)
  cov = model.weight_cov

  def var(c):
    blk = cov[c * b : (c + 1) * b, c * b : (c + 1) * b]
    return jnp.mean(jnp.einsum("gi,ij,gj->g", f, blk, f))

  def mean_square(c):
    return jnp.mean((f @ mu[c]) ** 2) + var(c)

  tiny = jnp.asarray(1e-12, cov.dtype)

  def total(fn, idx):
    return (
      jnp.maximum(sum((fn(c) for c in idx), jnp.zeros((), cov.dtype)), tiny)
      if idx
      else jnp.ones((), cov.dtype)
    )

  scales = {
    KNEE_FORCE_REDUCTION: total(mean_square, ch.knee),
    KNEE_FORCE_INCREASE: total(mean_square, ch.knee),
    MUSCLE_FORCE_REDUCTION: total(mean_square, ch.muscle),
    ANKLE_SYMMETRY: total(var, (ch.prosthesis_ankle,) if ch.prosthesis_ankle is not None else ()),
    CONTROL_CHANGE: total(var, ch.control),
    CONTROL_MAHALANOBIS: jnp.asarray(float(len(ch.control) * model.layout.n_basis), cov.dtype),
  }
  return jnp.stack([scales.get(n, jnp.ones((), cov.dtype)) for n in config.term_names])
