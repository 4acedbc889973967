"""Basis functions over phase, with closed-form integrals and Gram matrices.

A basis maps phase `phi` to `B` features `Phi(phi)`; a channel is `y(phi) = Phi(phi)^T w`.
Each basis provides

* ``evaluate(phi)``     -> `(..., B)`,
* ``integral(a, b)``    -> `∫_a^b Phi(phi) dphi`, shape `(B,)`,
* ``gram(a, b)``        -> `∫_a^b Phi Phi^T dphi`, shape `(B, B)`.

Gaussian: `exp(-(phi - c)^2 / (2 h^2))`; integrals via `erf`:

    ∫_a^b Phi_i      = h sqrt(pi/2) [erf((b - c_i)/(sqrt2 h)) - erf((a - c_i)/(sqrt2 h))]
    ∫_a^b Phi_i Phi_j = exp(-(c_i - c_j)^2 / (4 h^2)) h sqrt(pi)/2 [erf((b - m)/h) - erf((a - m)/h)],
                        m = (c_i + c_j) / 2.

von Mises (periodic, for cyclic gait): `exp(kappa (cos(2 pi (phi - c)) - 1))`. Its partial
integrals have no elementary closed form; they use composite Gauss–Legendre quadrature (validated
against adaptive quadrature to 1e-6 in the tests). The product of two von Mises bumps is again
one, which the Gram matrix uses.

Polynomial: shifted Legendre polynomials `P_k(2 phi - 1)`, `k < B`, with exact integrals
through their monomial coefficients.

A `Basis` is a pytree: its centres and width are traced leaves (a sweep over width is a vmap),
its kind is static.
"""

from __future__ import annotations

import dataclasses
import typing

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import erf

from mpipjax.config import BasisConfig

KINDS = typing.get_args(typing.get_type_hints(BasisConfig)["kind"])

# Composite Gauss-Legendre rule for the von Mises partial integrals.
_GL_PANELS = 32
_GL_ORDER = 8


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Basis:
  """Basis functions over phase (a pytree: `centers`, `width` traced; `kind` static)."""

  centers: jax.Array
  width: jax.Array
  kind: str = dataclasses.field(metadata=dict(static=True), default="gaussian")

  @property
  def n_basis(self) -> int:
    return self.centers.shape[-1]

  @property
  def periodic(self) -> bool:
    return self.kind == "vonmises"

  # -- evaluation --------------------------------------------------------------------------

  def evaluate(self, phi) -> jax.Array:
    """`Phi(phi)`, shape `phi.shape + (B,)`."""
    phi = jnp.asarray(phi)[..., None]
    c, h = self.centers, self.width
    if self.kind == "gaussian":
      return jnp.exp(-((phi - c) ** 2) / (2 * h**2))
    if self.kind == "vonmises":
      # cos(2 pi (phi - c)) = cos(2 pi phi) cos(2 pi c) + sin(2 pi phi) sin(2 pi c): one cosine
      # and one sine per phase instead of one cosine per phase and basis function (on a CPU a
      # vectorised cosine costs several times an exponential)
      t, tc = 2 * jnp.pi * phi, 2 * jnp.pi * c
      return jnp.exp(h * (jnp.cos(t) * jnp.cos(tc) + jnp.sin(t) * jnp.sin(tc) - 1.0))
    return _legendre(phi[..., 0], self.n_basis)

  __call__ = evaluate

  # -- integrals ---------------------------------------------------------------------------

  def integral(self, a, b) -> jax.Array:
    """`∫_a^b Phi(phi) dphi`, shape `(B,)`, in the basis's dtype."""
    return self._integral(a, b).astype(self.centers.dtype)

  def gram(self, a, b) -> jax.Array:
    """`∫_a^b Phi(phi) Phi(phi)^T dphi`, shape `(B, B)`, symmetric PSD, in the basis's dtype.

    (The quadrature nodes and Legendre coefficients are NumPy float64 constants: under
    ``jax_enable_x64`` they would otherwise turn a float32 basis's integrals into float64.)
    """
    return self._gram(a, b).astype(self.centers.dtype)

  def _integral(self, a, b) -> jax.Array:
    """`∫_a^b Phi(phi) dphi`, shape `(B,)`."""
    c, h = self.centers, self.width
    if self.kind == "gaussian":
      s = jnp.sqrt(2.0) * h
      return h * jnp.sqrt(jnp.pi / 2) * (erf((b - c) / s) - erf((a - c) / s))
    if self.kind == "vonmises":
      x, w = _gl_nodes(a, b)
      return jnp.einsum("q,qb->b", w, self.evaluate(x))
    coeffs = jnp.asarray(_legendre_coeffs(self.n_basis), dtype=jnp.result_type(a, b, float))
    k = jnp.arange(self.n_basis)
    mono = (b ** (k + 1) - a ** (k + 1)) / (k + 1)
    return coeffs @ mono

  def _gram(self, a, b) -> jax.Array:
    c, h = self.centers, self.width
    if self.kind == "gaussian":
      ci, cj = c[:, None], c[None, :]
      m = 0.5 * (ci + cj)
      scale = jnp.exp(-((ci - cj) ** 2) / (4 * h**2))
      return scale * h * jnp.sqrt(jnp.pi) / 2 * (erf((b - m) / h) - erf((a - m) / h))
    if self.kind == "vonmises":
      x, w = _gl_nodes(a, b)
      f = self.evaluate(x)
      return jnp.einsum("q,qi,qj->ij", w, f, f)
    coeffs = jnp.asarray(_legendre_coeffs(self.n_basis), dtype=jnp.result_type(a, b, float))
    k = jnp.arange(2 * self.n_basis - 1)
    mono = (b ** (k + 1) - a ** (k + 1)) / (k + 1)
    hankel = mono[jnp.arange(self.n_basis)[:, None] + jnp.arange(self.n_basis)[None, :]]
    return coeffs @ hankel @ coeffs.T

  def horizon_gram(self, a, length, cyclic: bool) -> jax.Array:
    """Gram over `[a, a + length]`; for cyclic models the part past phase 1 wraps to `[0, .]`.

    Periodic (von Mises) bases integrate straight through; others split at phase 1. `a` and
    `length` may be traced; `length` must lie in `[0, 1]`.
    """
    b = a + length
    if not cyclic or self.periodic:
      return self.gram(a, b if cyclic else jnp.minimum(b, 1.0))
    return self.gram(a, jnp.minimum(b, 1.0)) + self.gram(0.0, jnp.maximum(b - 1.0, 0.0))

  def horizon_integral(self, a, length, cyclic: bool) -> jax.Array:
    b = a + length
    if not cyclic or self.periodic:
      return self.integral(a, b if cyclic else jnp.minimum(b, 1.0))
    return self.integral(a, jnp.minimum(b, 1.0)) + self.integral(0.0, jnp.maximum(b - 1.0, 0.0))


def make_basis(config: BasisConfig, dtype=None) -> Basis:
  """The `Basis` a config describes: centres spread evenly over phase [0, 1]."""
  n = config.n_basis
  dtype = dtype or jnp.asarray(0.0).dtype
  if config.kind == "vonmises":
    centers = np.arange(n) / n  # periodic: last centre one spacing before 1 == 0
    spacing = 1.0 / n
    # Neighbours cross at exp(kappa (cos(pi spacing) - 1)) = 0.6 by default.
    width = config.width or float(np.log(0.6) / (np.cos(np.pi * spacing) - 1.0))
  elif config.kind == "gaussian":
    centers = np.linspace(0.0, 1.0, n)
    spacing = 1.0 / max(n - 1, 1)
    width = config.width or spacing
  else:
    centers = np.zeros(n)
    width = 1.0
  return Basis(jnp.asarray(centers, dtype), jnp.asarray(width, dtype), config.kind)


def min_samples(config: BasisConfig) -> int:
  """Fewest samples a demonstration needs for a well-posed fit of this basis."""
  return max(config.n_basis, 2)


def composite_gauss_legendre(order: int, panels: int) -> tuple[np.ndarray, np.ndarray]:
  """Nodes and weights `(panels order,)` on [0, 1] of the composite Gauss–Legendre rule with
  `panels` equal panels of `order` nodes (NumPy float64; the one rule of the basis integrals,
  the MPC horizon and the export)."""
  x, w = np.polynomial.legendre.leggauss(order)
  edges = np.linspace(0.0, 1.0, panels + 1)
  lo, width = edges[:-1, None], np.diff(edges)[:, None]
  return (lo + width * (x + 1) / 2).reshape(-1), (width * w / 2).reshape(-1)


def _gl_nodes(a, b):
  """Composite Gauss–Legendre nodes and weights on [a, b] (traced a, b).

  The rule is made in NumPy float64 and cast to the dtype of `a` and `b` here. JAX 0.10.2 keeps
  the conversion of a NumPy array once a trace has converted it: a module-level rule converted
  without a dtype in a float32 trace stayed float32 in a later ``jax.enable_x64`` program
  (which then lost 1e-8 relative accuracy), and in eager ``jnp.asarray`` calls too.
  """
  dtype = jnp.result_type(a, b, float)
  x01, w01 = (jnp.asarray(v, dtype) for v in composite_gauss_legendre(_GL_ORDER, _GL_PANELS))
  return a + (b - a) * x01, (b - a) * w01


def _legendre_coeffs(n: int) -> np.ndarray:
  """Monomial coefficients (rows) of the shifted Legendre polynomials `P_k(2 phi - 1)`."""
  out = np.zeros((n, n))
  for k in range(n):
    leg = np.polynomial.legendre.Legendre.basis(k, domain=[0.0, 1.0])
    poly = leg.convert(kind=np.polynomial.Polynomial, domain=[-1, 1], window=[-1, 1])
    coef = poly.coef
    out[k, : len(coef)] = coef
  return out


def _legendre(phi, n: int) -> jax.Array:
  """Shifted Legendre polynomials by the three-term recurrence (stable in float32)."""
  x = 2 * phi - 1
  out = [jnp.ones_like(x)]
  if n > 1:
    out.append(x)
  for k in range(1, n - 1):
    out.append(((2 * k + 1) * x * out[k] - k * out[k - 1]) / (k + 1))
  return jnp.stack(out, axis=-1)
