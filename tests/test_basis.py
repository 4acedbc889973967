import jax
import numpy as np
import pytest
from scipy.integrate import quad

from mpipjax.basis import KINDS, BasisConfig, make_basis


def _quad(f, a, b):
  return quad(f, a, b, epsabs=1e-13, epsrel=1e-12, limit=200)[0]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("a, b", [(0.0, 1.0), (0.13, 0.87), (0.7, 0.72)])
def test_integral_and_gram_match_quadrature(x64, kind, a, b):
  basis = make_basis(BasisConfig(kind, 6))
  f = lambda p: np.asarray(basis(p))
  integral = np.array([_quad(lambda p: f(p)[i], a, b) for i in range(6)])
  gram = np.array([[_quad(lambda p: f(p)[i] * f(p)[j], a, b) for j in range(6)] for i in range(6)])
  tol = 1e-6 if kind == "vonmises" else 1e-10
  np.testing.assert_allclose(basis.integral(a, b), integral, atol=tol, rtol=tol)
  np.testing.assert_allclose(basis.gram(a, b), gram, atol=tol, rtol=tol)


def test_vonmises_features_equal_the_textbook_formula(x64):
  # evaluate() expands cos(2 pi (phi - c)) by the angle-difference identity (one cosine and one
  # sine per phase); the reference is the formula as written, over phases beyond one cycle too
  basis = make_basis(BasisConfig("vonmises", 9))
  c, h = np.asarray(basis.centers), float(basis.width)
  phi = np.linspace(-2.0, 3.0, 1001)
  want = np.exp(h * (np.cos(2 * np.pi * (phi[:, None] - c)) - 1.0))
  np.testing.assert_allclose(np.asarray(basis(phi)), want, rtol=1e-13, atol=1e-300)
  # float32: within a few float32 ulps of the float64 formula (scaled by the width)
  b32 = make_basis(BasisConfig("vonmises", 9), dtype=np.float32)
  got = np.asarray(b32(phi.astype(np.float32)), np.float64)
  assert got.dtype == np.float64 and np.abs(got - want).max() < 20 * h * np.finfo(np.float32).eps


def test_vonmises_is_periodic_and_gaussian_is_not(x64):
  vm = make_basis(BasisConfig("vonmises", 8))
  np.testing.assert_allclose(vm(0.0), vm(1.0), atol=1e-12)
  np.testing.assert_allclose(vm.gram(0.9, 1.2), vm.gram(0.9, 1.0) + vm.gram(0.0, 0.2), atol=1e-9)
  g = make_basis(BasisConfig("gaussian", 8))
  assert not np.allclose(g(0.0), g(1.0))


@pytest.mark.parametrize("kind", ["gaussian", "polynomial"])
def test_horizon_gram_wraps_for_cyclic(x64, kind):
  basis = make_basis(BasisConfig(kind, 5))
  wrapped = basis.horizon_gram(0.8, 0.3, cyclic=True)
  np.testing.assert_allclose(wrapped, basis.gram(0.8, 1.0) + basis.gram(0.0, 0.1), atol=1e-12)
  clipped = basis.horizon_gram(0.8, 0.3, cyclic=False)
  np.testing.assert_allclose(clipped, basis.gram(0.8, 1.0), atol=1e-12)


def test_polynomial_is_legendre(x64):
  basis = make_basis(BasisConfig("polynomial", 5))
  x = np.linspace(0, 1, 7)
  ref = np.stack([np.polynomial.legendre.Legendre.basis(k)(2 * x - 1) for k in range(5)], -1)
  np.testing.assert_allclose(basis(x), ref, atol=1e-12)
  # Shifted Legendre polynomials are orthogonal on [0, 1] with norm 1 / (2k + 1).
  np.testing.assert_allclose(basis.gram(0.0, 1.0), np.diag(1 / (2 * np.arange(5) + 1)), atol=1e-12)


def test_width_is_traced_no_recompile():
  traces = []

  @jax.jit
  def total(basis):
    traces.append(1)
    return basis.gram(0.1, 0.6).sum()

  b = make_basis(BasisConfig("gaussian", 6))
  v1 = total(b)
  v2 = total(jax.tree_util.tree_map(lambda x: x, b.__class__(b.centers, b.width * 2, b.kind)))
  assert len(traces) == 1 and float(v1) != float(v2)


def test_grad_through_gram_matches_finite_difference(x64):
  b = make_basis(BasisConfig("gaussian", 4))
  f = lambda a: b.gram(a, a + 0.3).sum()
  g = jax.grad(f)(0.2)
  fd = (f(0.2 + 1e-6) - f(0.2 - 1e-6)) / 2e-6
  np.testing.assert_allclose(g, fd, rtol=1e-6)


@pytest.mark.parametrize(
  "kwargs, match",
  [
    (dict(kind="spline"), "basis.kind"),
    (dict(n_basis=0), "basis.n_basis"),
    (dict(width=-1.0), "basis.width"),
  ],
)
def test_bad_config(kwargs, match):
  with pytest.raises(ValueError, match=match):
    BasisConfig(**kwargs)
