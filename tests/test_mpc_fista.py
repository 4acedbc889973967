"""The accelerated projected gradient (``optimizer="fista"``): the exact box-QP optimum (BVLS and an
active-set enumeration), the Newton polish, the step's spectral radius, jit == no-jit, vmap ==
loop, no recompiles, gradients, the warm start, and the MPC problems of a filter state."""

import dataclasses
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax import enkf, mpc, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.bench.mpc import exact as _bvls_exact  # SciPy BVLS, the bench's reference too
from mpipjax.bench.mpc import random_box_qp as _random_box_qp  # the bench draws the same
from mpipjax.primitives import FitConfig, fit

FISTA = mpc.MPCConfig(optimizer="fista", n_candidates=1, iterations=30)


def _bvls(h, g, lo, hi):
  """Exact box-QP optimum: SciPy's bounded-variable least squares (`bench.mpc.exact`)."""
  return _bvls_exact(h, g, 0.0, lo, hi)


def _enumerate(h, g, lo, hi):
  """Global box-QP optimum by enumerating every active set (each weight at lo, at hi or free;
  `3^U` faces), for small `U` and any symmetric `H` (the face's stationary point where it is a
  feasible minimum on the face)."""
  u = lo.size
  best, best_j = None, np.inf
  for pattern in itertools.product((0, 1, 2), repeat=u):
    p = np.array(pattern)
    v = np.where(p == 0, lo, hi).astype(float)
    f = p == 2
    if f.any():
      hf = h[np.ix_(f, f)]
      if np.linalg.eigvalsh(hf)[0] <= 1e-12:
        continue
      v[f] = np.linalg.solve(hf, -(g[f] + h[np.ix_(f, ~f)] @ v[~f]))
      if np.any(v < lo - 1e-12) or np.any(v > hi + 1e-12):
        continue
    j = v @ h @ v + 2 * g @ v
    if j < best_j:
      best, best_j = v, j
  return best


_scale = jax.jit(mpc.scale_box_qp)
_polish = jax.jit(mpc.box_qp_polish, static_argnums=2)
_qp_cost = jax.jit(mpc.box_qp_cost)


def _cost(p, v):
  return v @ p[0] @ v + 2 * p[1] @ v + p[2]


@functools.cache
def _batched(cfg: mpc.MPCConfig):
  params = mpc.qp_params()
  return jax.jit(
    jax.vmap(
      lambda h, g, c, lo, hi, k: mpc.solve_problem(
        mpc.quadratic_problem(h, g, c, lo, hi), cfg, params, k
      )
    )
  )


def _solve_all(probs, cfg, dtype):
  stack = lambda i: jnp.asarray(np.stack([p[i] for p in probs]), dtype)
  keys = jax.random.split(jax.random.PRNGKey(0), len(probs))
  return _batched(cfg)(*(stack(i) for i in range(5)), keys)


@pytest.mark.parametrize("x64", [False, True])
def test_fista_reaches_the_exact_box_qp_optimum_for_8_and_20_weights(x64):
  rng = np.random.default_rng(0)
  probs = [_random_box_qp(rng) for _ in range(40)] + [
    _random_box_qp(rng, u=20, x=40) for _ in range(24)
  ]
  h, g, c, lo, hi = probs[0]  # plus a degenerate box (lo == hi in one coordinate)
  lo, hi = lo.copy(), hi.copy()
  lo[3] = hi[3] = 0.5 * (lo[3] + hi[3])
  probs.insert(1, (h, g, c, lo, hi))
  with jax.enable_x64(x64):
    dtype = jnp.float64 if x64 else jnp.float32
    by_size = {}
    for p in probs:
      by_size.setdefault(p[3].size, []).append(p)
    for u, group in by_size.items():
      sol = _solve_all(group, FISTA, dtype)
      v = np.asarray(sol.control_weights, np.float64)
      exact = np.array([_cost(p, _bvls(p[0], p[1], p[3], p[4])) for p in group])
      ours = np.array([_cost(p, x) for x, p in zip(v, group)])
      rel = (ours - exact) / np.abs(exact)
      active = [
        int(np.sum(np.isclose(x, p[3], atol=1e-9) | np.isclose(x, p[4], atol=1e-9)))
        for x, p in zip(v, group)
      ]
      print(
        f"U={u} x64={x64}: max relative gap {rel.max():.2e}, active bounds {np.bincount(active)}"
      )
      assert max(active) >= 3 and min(active) <= u // 4  # bound-constrained and mostly free
      as_dtype = lambda i: np.stack([p[i] for p in group]).astype(dtype)  # the bounds solved
      assert np.all(v >= as_dtype(3)) and np.all(v <= as_dtype(4))
      assert np.all(rel < (1e-9 if x64 else 1e-4)), rel
      assert np.all(rel > (-1e-12 if x64 else -1e-5))
      assert np.all(sol.stats.status == mpc.STATUS_OK)
      np.testing.assert_allclose(sol.cost, sol.term_costs.sum(axis=1), rtol=1e-5)
    v1 = np.asarray(_solve_all(probs[:2], FISTA, dtype).control_weights)[1]
    assert v1[3] == np.asarray(probs[1][3][3], dtype)  # the fixed weight stays at its bound
    # vmap over problems equals a loop of single solves
    single = jax.jit(
      lambda h, g, c, lo, hi, k: (
        mpc.solve_problem(
          mpc.quadratic_problem(h, g, c, lo, hi), FISTA, mpc.qp_params(), k
        ).control_weights
      )
    )
    keys = jax.random.split(jax.random.PRNGKey(0), len(by_size[8]))
    looped = [single(*(jnp.asarray(x, dtype) for x in p), k) for p, k in zip(by_size[8][:3], keys)]
    batched = _solve_all(by_size[8], FISTA, dtype).control_weights[:3]
    np.testing.assert_allclose(batched, np.stack(looped), rtol=0, atol=1e-12 if x64 else 2e-5)


def test_fista_finds_the_global_optimum_of_an_indefinite_qp_with_candidates(x64):
  # A nonconvex box QP (one negative eigenvalue): local minima at different vertices; with K
  # candidates the best one is the global optimum of an active-set enumeration.
  rng = np.random.default_rng(3)
  cfg = dataclasses.replace(FISTA, n_candidates=16, iterations=60)
  found = 0
  for _ in range(6):
    q = np.linalg.qr(rng.normal(size=(4, 4)))[0]
    h = q @ np.diag([-0.5, 0.3, 1.0, 2.0]) @ q.T
    g = rng.normal(size=4) * 0.3
    lo, hi = -np.ones(4), np.ones(4)
    ref = _enumerate(h, g, lo, hi)
    sol = _solve_all([(h, g, 0.0, lo, hi)], cfg, jnp.float64)
    v = np.asarray(sol.control_weights)[0]
    j, j_ref = v @ h @ v + 2 * g @ v, ref @ h @ ref + 2 * g @ ref
    assert j >= j_ref - 1e-12  # nothing beats the global optimum
    found += bool(j <= j_ref + 1e-9 * abs(j_ref))
    assert np.all(np.isfinite(np.asarray(sol.candidate_costs)))
  assert found == 6


def test_polish_lands_on_the_optimum_from_its_face_and_never_raises_the_cost(x64):
  rng = np.random.default_rng(1)
  for _ in range(5):
    h, g, _, lo, hi = _random_box_qp(rng)
    v_star = _bvls(h, g, lo, hi)
    qp = _scale(jnp.asarray(h), jnp.asarray(g), jnp.asarray(lo), jnp.asarray(hi))
    y_star = (v_star - lo) / np.asarray(qp.scale)
    at_bound = np.isclose(v_star, lo, atol=1e-10) | np.isclose(v_star, hi, atol=1e-10)
    assert at_bound.any()
    # the free weights perturbed, the bound ones exactly at their bound: one step is exact
    y = np.where(at_bound, np.round(y_star / np.asarray(qp.upper)) * np.asarray(qp.upper), y_star)
    y = np.clip(y + (~at_bound) * 0.05 * rng.normal(size=y.shape), 0, np.asarray(qp.upper))
    one = np.asarray(_polish(qp, jnp.asarray(y), 1))
    np.testing.assert_allclose(lo + np.asarray(qp.scale) * one, v_star, atol=1e-9 * np.ptp(hi - lo))
    # from anywhere in the box each step keeps the cost (or lowers it) and the point feasible
    y = rng.uniform(0, 1, y.shape) * np.asarray(qp.upper)
    costs = [float(_qp_cost(qp, jnp.asarray(y)))]
    for _ in range(4):
      y = np.asarray(_polish(qp, jnp.asarray(y), 1))
      assert np.all(y >= 0) and np.all(y <= np.asarray(qp.upper))
      costs.append(float(_qp_cost(qp, jnp.asarray(y))))
    assert np.all(np.diff(costs) <= 0), costs


def test_scaled_problem_has_unit_spectrum_and_the_same_minimiser(x64):
  rng = np.random.default_rng(2)
  for indefinite in (False, True):
    h, g, _, lo, hi = _random_box_qp(rng)
    if indefinite:
      h = h - 1.5 * np.linalg.eigvalsh(h)[1] * np.eye(8)  # one or two negative eigenvalues
    qp = _scale(jnp.asarray(h), jnp.asarray(g), jnp.asarray(lo), jnp.asarray(hi))
    eig = np.linalg.eigvalsh(np.asarray(qp.hessian))
    # the step 1/2 is safe (|eig| <= 1) and not timid (the power estimate is within its margin)
    assert np.max(np.abs(eig)) <= 1.0 + 1e-12
    assert np.max(np.abs(eig)) >= 1.0 / mpc._POWER_MARGIN - 1e-3
    # the same problem: J(lo + scale y) = y^T A y + 2 b^T y scaled by a constant, plus a constant
    ys = rng.uniform(0, 1, (3, 8)) * np.asarray(qp.upper)
    vs = lo + np.asarray(qp.scale) * ys
    j = np.einsum("ku,uv,kv->k", vs, h, vs) + 2 * vs @ g
    jy = np.array([float(_qp_cost(qp, jnp.asarray(y))) for y in ys])
    ratio = (j[1:] - j[0]) / (jy[1:] - jy[0])
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-9)
    assert ratio[0] > 0


TRACES = []


@functools.cache
def _model():
  with jax.enable_x64(True):
    return fit(synthetic.cyclic_demos(20, seed=0), FitConfig(basis=BasisConfig("vonmises", 8)))


@functools.cache
def _state(start: int):
  model = _model()
  with jax.enable_x64(True):
    params = enkf.default_params(model)
    state = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
    obs, _ = synthetic.stream(1, seed=3, offset=0.02)
    mask = np.zeros(obs.shape, bool)
    mask[:, :4] = True
    run = jax.jit(lambda s, o, m: enkf.filter(model, params, s, o, m, method="sqrt")[0])
    return run(state, jnp.asarray(obs[start : start + 25]), jnp.asarray(mask[start : start + 25]))


CFG = mpc.MPCConfig(optimizer="fista", n_candidates=4, iterations=40)


@functools.cache
def _solver():
  model = _model()

  def run(state, params, key, warm):
    TRACES.append(1)
    return mpc.solve(model, state, CFG, params, key, warm)

  return jax.jit(run)


@functools.cache
def _prepare():
  model = _model()
  return jax.jit(lambda s, p: mpc.prepare(model, s, CFG, p))


def _exact_of_problem(model, state, params):
  prob = _prepare()(state, params)
  coef = np.asarray(params.cost_weights / params.term_scales)
  h = np.einsum("l,luv->uv", coef, np.asarray(prob.terms.hessian))
  g = coef @ np.asarray(prob.terms.linear)
  c = coef @ np.asarray(prob.terms.constant)
  v = _bvls(0.5 * (h + h.T), g, np.asarray(prob.lower), np.asarray(prob.upper))
  return v, v @ h @ v + 2 * g @ v + c, prob


def test_mpc_solve_with_fista_is_exact_jit_equals_nojit_and_never_recompiles(x64):
  model = _model()
  params = mpc.default_params(
    model, CFG, {"knee_force_reduction": 1.0, "control_change": 0.1, "control_mahalanobis": 0.3}
  )
  key = jax.random.PRNGKey(0)
  solve = _solver()
  warm = jnp.zeros((8,))
  states = [_state(s) for s in (0, 30)]
  results = [solve(s, params, key, warm) for s in states]
  for s, r in zip(states, results):
    v_star, j_star, _ = _exact_of_problem(model, s, params)
    assert abs(float(r.cost) - j_star) <= 1e-9 * abs(j_star)
    np.testing.assert_allclose(r.control_weights, v_star, atol=1e-7)
    assert float(r.stats.projected_gradient_norm) < 1e-7
  # no jit (a short solve of this problem, unjitted): the same numbers as jitted
  _, _, prob = _exact_of_problem(model, states[1], params)
  short = dataclasses.replace(CFG, iterations=3, n_candidates=2)
  jitted = jax.jit(lambda p: mpc.solve_problem(p, short, params, key, warm))(prob)
  with jax.disable_jit():
    plain = mpc.solve_problem(prob, short, params, key, warm)
  np.testing.assert_allclose(plain.candidate_weights, jitted.candidate_weights, atol=1e-12)
  np.testing.assert_allclose(plain.cost, jitted.cost, rtol=1e-12)
  # other traced numbers, another key and warm start: no recompilation
  n = len(TRACES)
  other = mpc.default_params(model, CFG, {"muscle_force_reduction": 1.0, "control_change": 1.0})
  out = solve(states[0], other, jax.random.PRNGKey(5), warm + 0.01)
  assert np.isfinite(float(out.cost)) and len(TRACES) == n


def test_warm_start_is_the_first_candidate_and_leaves_the_optimum_alone(x64):
  model = _model()
  params = mpc.default_params(model, CFG)
  state = _state(30)
  solve = _solver()
  iu = mpc.control_weight_indices(model, CFG)
  lo, hi = np.asarray(model.weight_lo)[iu], np.asarray(model.weight_hi)[iu]
  cold = solve(state, params, jax.random.PRNGKey(0), jnp.asarray(np.asarray(_mean_u(state, iu))))
  warm_at = jnp.asarray(lo - 1.0)  # outside the box: clipped into it
  warm = solve(state, params, jax.random.PRNGKey(0), warm_at)
  np.testing.assert_allclose(warm.candidate_starts[0], lo)
  np.testing.assert_allclose(warm.candidate_starts[1:], cold.candidate_starts[1:])
  np.testing.assert_allclose(warm.control_weights, cold.control_weights, atol=1e-7 * np.ptp(hi))
  # from the previous tick's optimum: the same optimum as a cold start
  again = solve(state, params, jax.random.PRNGKey(0), cold.control_weights)
  np.testing.assert_allclose(again.control_weights, cold.control_weights, atol=1e-9)
  # without a warm start the first start is the posterior mean (the Adam path's behaviour)
  none = mpc.solve(model, state, CFG, params, jax.random.PRNGKey(0))
  np.testing.assert_allclose(none.candidate_starts[0], np.clip(_mean_u(state, iu), lo, hi))


def _mean_u(state, iu):
  return np.asarray(enkf.weight_posterior(state)[0])[iu]


def test_grad_of_fista_optimal_cost_matches_finite_differences_and_envelope(x64):
  model = _model()
  params = mpc.default_params(model, CFG, {"knee_force_reduction": 1.0, "control_change": 0.1})
  i = CFG.cost.term_names.index("control_change")
  state = _state(0)
  solve = _solver()
  warm = jnp.zeros((8,))
  with_weight = lambda w: params._replace(cost_weights=params.cost_weights.at[i].set(w))
  optimal = lambda w: solve(state, with_weight(w), jax.random.PRNGKey(0), warm).cost
  g = float(jax.jit(jax.grad(optimal))(0.1))
  h = 1e-4
  fd = (float(optimal(0.1 + h)) - float(optimal(0.1 - h))) / (2 * h)
  assert np.isfinite(g) and g > 0
  np.testing.assert_allclose(g, fd, rtol=1e-5)
  r = solve(state, params, jax.random.PRNGKey(0), warm)
  np.testing.assert_allclose(g, r.term_values[i] / params.term_scales[i], rtol=1e-6)


def test_fista_with_control_subspace_solves_the_reduced_qp(x64):
  rng = np.random.default_rng(7)
  cfg = dataclasses.replace(FISTA, iterations=200)
  params = mpc.qp_params()
  h, g, c, lo, hi = _random_box_qp(rng)
  lo, hi = lo - 100.0, hi + 100.0  # the box does not bind: the reduced QP's own optimum
  b = np.linalg.qr(rng.normal(size=(8, 2)))[0]
  a = 0.5 * (lo + hi)
  prob = mpc.quadratic_problem(h, g, c, lo, hi, starts=a[None])._replace(directions=jnp.asarray(b))
  v = np.asarray(
    jax.jit(lambda p: mpc.solve_problem(p, cfg, params, jax.random.PRNGKey(0)))(
      prob
    ).control_weights
  )
  z = -np.linalg.solve(b.T @ h @ b, b.T @ (h @ a + g))
  np.testing.assert_allclose(v, a + b @ z, atol=1e-8 * np.max(np.abs(a + b @ z)))
