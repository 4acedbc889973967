"""MPC: exact box-QP references, Gram vs quadrature, dense conditionals, control direction,
vmap over cost weights, no recompiles, gradients through the solver, input errors; the
Mahalanobis term and the trust region."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax import costs, enkf, mpc, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.bench.mpc import exact as _bvls_exact  # SciPy BVLS, the bench's reference too
from mpipjax.bench.mpc import random_box_qp as _random_box_qp  # the bench draws the same
from mpipjax.primitives import FitConfig, fit

KNEE, MUSCLE, ANKLE, CONTROL = 4, 5, 3, 6
OBSERVED = [0, 1, 2, 3]


@functools.cache
def _model(x64: bool, kind: str = "vonmises", cyclic: bool = True):
  with jax.enable_x64(x64):
    return fit(
      synthetic.cyclic_demos(20, seed=0), FitConfig(basis=BasisConfig(kind, 8), cyclic=cyclic)
    )


@functools.cache
def _state(x64: bool, start: int = 0, offset: float = 0.02):
  """The filter state after 25 samples from sample `start` of a held-out walk with control
  offset `offset` (sensors only; one compiled filter for every start)."""
  model = _model(x64)
  with jax.enable_x64(x64):
    params = enkf.default_params(model)
    state = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
    obs, _ = synthetic.stream(1, seed=3, offset=offset)
    mask = np.zeros(obs.shape, bool)
    mask[:, OBSERVED] = True
    run = _filter(x64)
    return run(state, jnp.asarray(obs[start : start + 25]), jnp.asarray(mask[start : start + 25]))


@functools.cache
def _filter(x64: bool):
  model = _model(x64)
  params = enkf.default_params(model)
  return jax.jit(lambda s, o, m: enkf.filter(model, params, s, o, m, method="sqrt")[0])


TRACES = []


@functools.cache
def _solver(x64: bool):
  """One jitted `mpc.solve` (default config) shared by the tests; counts its traces."""
  model = _model(x64)
  cfg = mpc.MPCConfig()

  def run(state, params, key):
    TRACES.append(1)
    return mpc.solve(model, state, cfg, params, key)

  return jax.jit(run)


def _prior_state(model, phase):
  """Members = the demonstrations' weights, all at `phase` (no filtering needed)."""
  e = model.demo_weights.shape[0]
  ens = jnp.concatenate(
    [jnp.full((e, 1), phase), jnp.full((e, 1), 0.01), model.demo_weights], axis=1
  )
  return enkf.FilterState(ens, model.demo_weights)


def _exact_box_qp(h, g, c, lo, hi):
  """Exact `min v^T H v + 2 g^T v + c` on `[lo, hi]` (H positive definite), by SciPy's
  bounded-variable least squares (`bench.mpc.exact`): the optimum, its value and how many free
  coordinates sit at a bound."""
  v = _bvls_exact(h, g, c, lo, hi)
  at_bound = np.isclose(v, lo, rtol=0, atol=1e-9) | np.isclose(v, hi, rtol=0, atol=1e-9)
  return v, v @ h @ v + 2 * g @ v + c, int(np.sum(at_bound & (lo != hi)))


def test_projected_gradient_matches_exact_box_qp_optimum():
  rng = np.random.default_rng(0)
  probs = [_random_box_qp(rng) for _ in range(48)]
  h, g, c, lo, hi = probs[0]  # plus one with a degenerate box (lo == hi in one coordinate)
  lo, hi = lo.copy(), hi.copy()
  lo[3] = hi[3] = 0.5 * (lo[3] + hi[3])
  probs.append((h, g, c, lo, hi))
  refs = [_exact_box_qp(*p) for p in probs]
  stack = lambda i: jnp.asarray(np.stack([p[i] for p in probs]), jnp.float32)
  cfg = mpc.MPCConfig()
  params = mpc.qp_params()
  solve = jax.jit(
    jax.vmap(
      lambda h, g, c, lo, hi, k: mpc.solve_problem(
        mpc.quadratic_problem(h, g, c, lo, hi), cfg, params, k
      )
    )
  )
  keys = jax.random.split(jax.random.PRNGKey(0), len(probs))
  sol = solve(stack(0), stack(1), stack(2), stack(3), stack(4), keys)
  v = np.asarray(sol.control_weights, np.float64)
  ours = np.array([x @ p[0] @ x + 2 * p[1] @ x + p[2] for x, p in zip(v, probs)])
  exact = np.array([r[1] for r in refs])
  active = np.array([r[2] for r in refs])
  rel = (ours - exact) / np.abs(exact)
  print("active bounds per problem:", np.bincount(active), "max relative gap", rel.max())
  assert (active == 0).any() and (active >= 3).any()  # interior and bound-constrained optima
  assert np.all(v >= np.stack([p[3] for p in probs]) - 1e-6)
  assert np.all(v <= np.stack([p[4] for p in probs]) + 1e-6)
  assert np.all(rel < 1e-4), rel
  assert np.all(rel > -1e-5)  # nobody beats the exact optimum (float32 rounding aside)
  np.testing.assert_allclose(v[-1, 3], probs[-1][3][3], rtol=1e-6)  # the fixed coordinate
  # The solver's own accounting: best candidate is the reported one, costs sum over terms.
  np.testing.assert_allclose(sol.cost, sol.candidate_costs.min(axis=1), rtol=1e-5)
  np.testing.assert_allclose(sol.cost, sol.term_costs.sum(axis=1), rtol=1e-5)
  assert np.all(sol.stats.status == mpc.STATUS_OK)


def test_gram_cost_equals_quadrature_cost_including_wrap(x64):
  # A user term that integrates the knee force squared by quadrature must equal the closed
  # form Gram term; von Mises / Gaussian, cyclic (wrap past phase 1) and non-cyclic (clip).
  knee_sq = costs.UserTerm("knee_sq_quadrature", lambda traj, phases: traj[:, KNEE] ** 2)
  change_sq = costs.UserTerm("control_sq", lambda traj, phases: traj[:, CONTROL] ** 2)
  cfg = mpc.MPCConfig(
    cost=costs.CostConfig(user_terms=(knee_sq, change_sq)), quadrature_order=16, quadrature_panels=4
  )
  rng = np.random.default_rng(1)
  for kind, cyclic in (("vonmises", True), ("gaussian", True), ("gaussian", False)):
    model = _model(True, kind, cyclic)

    @jax.jit
    def evaluate(state, params, v, grid):
      prob = mpc.prepare(model, state, cfg, params)
      return (
        mpc.term_values(prob, cfg, v),
        mpc.term_values(prob, cfg, v - prob.control_mean),
        mpc.trajectories(model, prob, v, grid),
      )

    iu = mpc.control_weight_indices(model, cfg)
    lo, hi = np.asarray(model.weight_lo)[iu], np.asarray(model.weight_hi)[iu]
    for phase, horizon in ((0.2, 0.3), (0.85, 0.4), (0.6, 1.0)):
      params = mpc.default_params(model, cfg, signal_horizon=horizon, control_horizon=horizon)
      # Dense reference grid, split at phase 1 (a Gaussian basis jumps there when wrapped).
      end = phase + horizon if cyclic else min(phase + horizon, 1.0)
      first = np.linspace(phase, min(end, 1.0 - 1e-12), 10001)
      second = np.linspace(1.0, max(end, 1.0), 10001)
      grid = np.concatenate([first, second])
      v = lo + (hi - lo) * rng.uniform(size=len(iu))
      vals, vals0, traj = evaluate(_prior_state(model, phase), params, v, grid)
      d, d0 = mpc.term_dict(cfg, vals), mpc.term_dict(cfg, vals0)
      np.testing.assert_allclose(d["knee_sq_quadrature"], d["knee_force_reduction"], rtol=1e-9)
      np.testing.assert_allclose(d["knee_force_increase"], -d["knee_force_reduction"])
      # Control change = ∫ (Phi^T (v - mu_u))^2: the control channel at v - mu_u, squared.
      np.testing.assert_allclose(d0["control_sq"], d["control_change"], rtol=1e-9)
      # An independent dense reference: trapezoid over a fine phase grid.
      sq = np.asarray(traj)[:, KNEE] ** 2
      ref = np.trapezoid(sq[:10001], first) + np.trapezoid(sq[10001:], second)
      np.testing.assert_allclose(d["knee_force_reduction"], ref, rtol=1e-6)


def test_conditional_prediction_equals_dense_gaussian_conditional(x64):
  model = _model(True)
  state = _state(True)
  cfg = mpc.MPCConfig()
  iu = mpc.control_weight_indices(model, cfg)
  w = np.asarray(state.weights)
  for s, r, lam in ((0.0, 0.0, 0.0), (0.1, 1e-6, 0.5), (0.3, 1e-3, 1.0)):
    mean, cov = mpc.shrunk_posterior(model, state, s, r, lam)
    # Dense float64 reference of the shrinkage.
    c = (1 - lam) * np.cov(w, rowvar=False) + lam * np.asarray(model.weight_cov)
    d = np.diag(c)
    ch = np.repeat(d.reshape(7, 8).mean(1), 8)
    c_ref = (1 - s) * c + np.diag(s * d + r * ch)
    np.testing.assert_allclose(cov, c_ref, rtol=1e-10, atol=1e-12 * np.abs(c_ref).max())
    np.testing.assert_allclose(mean, w.mean(0), rtol=1e-12)
    # the columns the MPC reads (prepare): the same numbers at U / W of the work
    mean_c, cols = mpc.shrunk_posterior_columns(model, state, iu, s, r, lam)
    np.testing.assert_allclose(cols, c_ref[:, iu], rtol=1e-10, atol=1e-12 * np.abs(c_ref).max())
    np.testing.assert_allclose(mean_c, mean, rtol=1e-14)
    for full, part in zip(
      mpc.predictive_map(mean, cov, iu, "conditional"),
      mpc.predictive_map(mean, cols, iu, "conditional"),
    ):
      np.testing.assert_allclose(part, full, rtol=1e-9, atol=1e-12 * np.abs(np.asarray(full)).max())
    if s == 0.0 and lam == 0.0:
      with pytest.raises(ValueError, match=r"cov: expected shape \(56, 56\) or \(56, 8\)"):
        mpc.predictive_map(mean, cols[:, :3], iu)
      c_ref = c_ref + 1e-6 * np.diag(ch)  # the raw ensemble covariance is rank deficient
      mean, cov = jnp.asarray(w.mean(0)), jnp.asarray(c_ref)
    offset, gain = mpc.predictive_map(mean, cov, iu, "conditional")
    c_np, m_np = np.asarray(cov), np.asarray(mean)
    ix = np.setdiff1d(np.arange(56), iu)
    v = np.asarray(model.weight_lo)[iu] + 0.3 * np.asarray(model.weight_hi - model.weight_lo)[iu]
    ref = m_np[ix] + c_np[np.ix_(ix, iu)] @ np.linalg.inv(c_np[np.ix_(iu, iu)]) @ (v - m_np[iu])
    pred = np.asarray(offset + gain @ v)
    np.testing.assert_allclose(pred[ix], ref, rtol=1e-7, atol=1e-9 * np.abs(ref).max())
    np.testing.assert_allclose(pred[iu], v, rtol=1e-12)
    paper_off, paper_gain = mpc.predictive_map(mean, cov, iu, "paper")
    paper = np.asarray(paper_off + paper_gain @ v)
    np.testing.assert_allclose(paper[ix], c_np[np.ix_(ix, iu)] @ v, rtol=1e-10)


def test_knee_reduction_lowers_and_increase_raises_the_command_and_predicted_knee():
  # synthetic: knee = ... + 3000 * effect(phi) * control(phi), effect > 0: lower control,
  # lower knee force. The MPC must find that from the learned model alone.
  model = _model(False)
  cfg = mpc.MPCConfig()
  solve = _solver(False)

  @jax.jit
  def reactive(state, params, grid):  # what the IP alone predicts (v = posterior mean)
    prob = mpc.prepare(model, state, cfg, params)
    return (
      mpc.trajectories(model, prob, prob.control_mean, grid),
      mpc.command(model, cfg, prob.control_mean, prob.phase),
      prob.lower,
      prob.upper,
    )

  for start, offset in ((0, 0.02), (10, -0.02)):  # from phases ~0.24 and ~0.37: large effect
    state = _state(False, start, offset)
    down, up = (
      solve(
        state,
        mpc.default_params(model, cfg, {name: 1.0, "control_change": 0.1}),
        jax.random.PRNGKey(0),
      )
      for name in ("knee_force_reduction", "knee_force_increase")
    )
    grid = down.grid_phases
    ip, ip_command, lo, hi = reactive(state, mpc.default_params(model, cfg), grid)
    ip, ip_command = np.asarray(ip), float(ip_command[0])
    knee_ip = np.trapezoid(ip[:, KNEE] ** 2, grid)
    knee_down = np.trapezoid(np.asarray(down.trajectories[:, KNEE]) ** 2, grid)
    knee_up = np.trapezoid(np.asarray(up.trajectories[:, KNEE]) ** 2, grid)
    print(
      f"start={start}: command down {float(down.command[0]):.4f} < IP {ip_command:.4f} < "
      f"up {float(up.command[0]):.4f}; ∫knee² {knee_down:.4g} < {knee_ip:.4g} < "
      f"{knee_up:.4g}"
    )
    assert float(down.command[0]) < ip_command - 1e-3 < float(up.command[0]) - 2e-3
    assert knee_down < 0.95 * knee_ip and knee_up > 1.05 * knee_ip
    # The mean control over the horizon moves the same way (not only at the current phase).
    assert (
      np.mean(down.trajectories[:, CONTROL])
      < np.mean(ip[:, CONTROL])
      < np.mean(up.trajectories[:, CONTROL])
    )
    # Against the synthetic world's truth, d knee / d u = profiles(u = 1) - profiles(u = 0)
    # (linear): the knee force really drops. With the knee term alone the optimum is the box
    # edge along the demonstrated (constant-offset) direction and the predicted change matches
    # the true one; the pure posterior (prior_blend = 0) over-promises several times (the
    # reason for the default blend; see mpc.py).
    at = lambda u: synthetic.profiles(np.asarray(grid), np.ones(4), u)[:, KNEE]
    slope = at(1.0) - at(0.0)

    def change(r):
      predicted = np.mean(np.asarray(r.trajectories[:, KNEE]) - ip[:, KNEE])
      true = np.mean(slope * (np.asarray(r.trajectories[:, CONTROL]) - ip[:, CONTROL]))
      return predicted, true

    knee_only = {
      lam: solve(
        state,
        mpc.default_params(model, cfg, {"knee_force_reduction": 1.0}, prior_blend=lam),
        jax.random.PRNGKey(0),
      )
      for lam in (0.5, 0.0)
    }
    (p_d, t_d), (p_b, t_b), (p_p, t_p) = (
      change(down),
      change(knee_only[0.5]),
      change(knee_only[0.0]),
    )
    print(
      f"  knee change predicted / true (N): with control change {p_d:.0f} / {t_d:.0f}; "
      f"knee only {p_b:.0f} / {t_b:.0f}; pure posterior {p_p:.0f} / {t_p:.0f}"
    )
    assert t_d < -10 and t_b < -50
    assert abs(p_b - t_b) < 0.15 * abs(t_b)
    assert abs(p_p) > 3 * abs(t_p)
    # The control channel of the predicted trajectories is the command at the first phase.
    np.testing.assert_allclose(down.trajectories[0, CONTROL], down.command[0], rtol=1e-5)
    # Knee-force increase is concave: its optimum sits on the box.
    v = np.asarray(up.control_weights)
    at_bound = np.isclose(v, lo, atol=1e-6) | np.isclose(v, hi, atol=1e-6)
    assert at_bound.mean() > 0.5
    for r in (down, up):
      assert int(r.stats.status) == mpc.STATUS_OK
      np.testing.assert_allclose(r.cost, r.term_costs.sum(), rtol=1e-5, atol=1e-7)
      np.testing.assert_allclose(r.cost, r.candidate_costs.min(), rtol=1e-5, atol=1e-7)
      assert r.candidate_weights.shape == (cfg.n_candidates, 8)


def test_vmap_over_16_cost_weight_vectors_equals_loop_and_params_never_recompile():
  model = _model(False)
  state = _state(False)
  cfg = mpc.MPCConfig()
  base = mpc.default_params(model, cfg)
  single = _solver(False)
  key = jax.random.PRNGKey(0)
  rng = np.random.default_rng(0)
  weights = np.zeros((16, cfg.cost.n_terms), np.float32)
  weights[:, :3] = rng.uniform(0, 1, (16, 3)) * (rng.uniform(size=(16, 3)) < 0.7)
  weights[:, 4] = rng.uniform(0.01, 1.0, 16)  # ablations: zeros switch terms off
  weights = jnp.asarray(weights)
  batched = jax.jit(
    jax.vmap(lambda w: mpc.solve(model, state, cfg, base._replace(cost_weights=w), key))
  )(weights)
  looped = [single(state, base._replace(cost_weights=w), key) for w in weights]
  np.testing.assert_allclose(batched.cost, [r.cost for r in looped], rtol=1e-5, atol=1e-7)
  # float32: vmapped and single matmuls round differently over 200 iterations; 2e-5 rad.
  np.testing.assert_allclose(
    batched.command, np.stack([r.command for r in looped]), rtol=0, atol=2e-5
  )
  np.testing.assert_allclose(
    batched.term_costs,
    np.stack([r.term_costs for r in looped]),
    rtol=1e-4,
    atol=1e-5 * float(np.abs(batched.cost).max()),
  )
  n = len(TRACES)
  # Every traced number changes; none recompiles.
  for over in (
    dict(signal_horizon=0.4, control_horizon=0.1),
    dict(learning_rate=0.05),
    dict(shrinkage=0.3, ridge=1e-4, prior_blend=0.9),
    dict(final_learning_rate=0.1),
    dict(term_scales=np.ones(cfg.cost.n_terms)),
    dict(mahalanobis_floor=0.05, mahalanobis_ridge=0.01),
  ):
    out = single(state, mpc.default_params(model, cfg, **over), jax.random.PRNGKey(1))
    assert np.isfinite(float(out.cost))
  assert len(TRACES) == n, "changing MPCParams recompiled"


def test_grad_of_optimal_cost_wrt_cost_weight_matches_finite_differences(x64):
  model = _model(True)
  state = _state(True)
  cfg = mpc.MPCConfig()
  params = mpc.default_params(model, cfg, {"knee_force_reduction": 1.0, "control_change": 0.1})
  i = cfg.cost.term_names.index("control_change")
  solve = _solver(True)
  with_weight = lambda w: params._replace(cost_weights=params.cost_weights.at[i].set(w))
  optimal_cost = lambda w: solve(state, with_weight(w), jax.random.PRNGKey(0)).cost
  g = float(jax.jit(jax.grad(optimal_cost))(0.1))
  h = 1e-4
  fd = (float(optimal_cost(0.1 + h)) - float(optimal_cost(0.1 - h))) / (2 * h)
  assert np.isfinite(g) and g > 0
  np.testing.assert_allclose(g, fd, rtol=1e-5)
  # Envelope theorem: dJ*/d alpha_l = T_l(v*) / s_l.
  r = solve(state, params, jax.random.PRNGKey(0))
  np.testing.assert_allclose(g, r.term_values[i] / params.term_scales[i], rtol=1e-5)


def test_command_clipped_into_box_implied_range_and_fallback_on_nan():
  model = _model(False)
  state = _state(False)
  cfg = mpc.MPCConfig()
  params = mpc.default_params(model, cfg)
  iu = mpc.control_weight_indices(model, cfg)
  lo, hi = model.weight_lo[iu], model.weight_hi[iu]
  phase = 0.3
  np.testing.assert_allclose(
    mpc.command(model, cfg, hi + 1.0, phase, lo, hi), mpc.command(model, cfg, hi, phase), rtol=1e-6
  )
  np.testing.assert_allclose(
    mpc.command(model, cfg, lo - 1.0, phase, lo, hi), mpc.command(model, cfg, lo, phase), rtol=1e-6
  )
  # A NaN cost weight makes every candidate non-finite: the clipped posterior mean is returned.
  bad = params._replace(cost_weights=params.cost_weights.at[0].set(jnp.nan))
  r = _solver(False)(state, bad, jax.random.PRNGKey(0))
  assert int(r.stats.status) == mpc.STATUS_FALLBACK and int(r.stats.n_finite) == 0
  mean, _ = enkf.weight_posterior(state)
  np.testing.assert_allclose(r.control_weights, np.clip(mean[iu], lo, hi), rtol=1e-6)
  assert np.all(np.isfinite(r.command))


def test_bad_inputs_raise_before_jit():
  model = _model(False)
  state = _state(False)
  cfg = mpc.MPCConfig()
  with pytest.raises(
    ValueError,
    match=r"unknown term\(s\) \['knee'\]; valid terms: "
    r"\['knee_force_reduction'",
  ):
    mpc.default_params(model, cfg, {"knee": 1.0})
  with pytest.raises(ValueError, match="ankle_symmetry.*unavailable"):
    mpc.default_params(model, cfg, {"ankle_symmetry": 1.0})
  with pytest.raises(ValueError, match="control: unknown channel 'prosthesis_offset'"):
    mpc.validate(model, mpc.MPCConfig(cost=costs.CostConfig(control="prosthesis_offset")))
  with pytest.raises(ValueError, match="control: channel 'knee_force' is in group 'latent'"):
    mpc.validate(model, mpc.MPCConfig(cost=costs.CostConfig(control="knee_force")))
  with pytest.raises(ValueError, match="knee_channels: unknown channel 'knee_l'"):
    mpc.default_params(model, mpc.MPCConfig(cost=costs.CostConfig(knee_channels=("knee_l",))))
  for bad in (0.0, -0.1, 1.5):
    with pytest.raises(ValueError, match=r"signal_horizon: expected in \(0, 1\]"):
      mpc.default_params(model, cfg, signal_horizon=bad)
  with pytest.raises(ValueError, match="control_horizon"):
    mpc.default_params(model, cfg, control_horizon=0.0)
  with pytest.raises(ValueError, match="learning_rate"):
    mpc.default_params(model, cfg, learning_rate=-1.0)
  six = mpc.default_params(model, cfg)._replace(learning_rate=-jnp.arange(1.0, 7.0))
  with pytest.raises(
    ValueError,
    match=r"learning_rate: expected > 0, got -1.0 at index 0, .*"
    r"-4.0 at index 3 \(6 bad entries in all\)$",
  ):
    mpc.check_values(six)  # a batch of six settings: the first four bad ones are named
  with pytest.raises(ValueError, match="shrinkage"):
    mpc.default_params(model, cfg, shrinkage=2.0)
  with pytest.raises(ValueError, match="unknown MPC param"):
    mpc.default_params(model, cfg, horizon=0.3)
  with pytest.raises(ValueError, match="optimizer"):
    mpc.MPCConfig(optimizer="bfgs")
  with pytest.raises(ValueError, match="prediction"):
    mpc.MPCConfig(prediction="exact")
  with pytest.raises(ValueError, match="n_candidates"):
    mpc.MPCConfig(n_candidates=0)
  # Bounds with lo > hi: raised when the function is traced, before anything compiles.
  iu = mpc.control_weight_indices(model, cfg)
  swapped = model._replace(weight_lo=model.weight_lo.at[iu[2]].set(model.weight_hi[iu[2]] + 1))
  params = mpc.default_params(model, cfg)
  with pytest.raises(ValueError, match="lo > hi at 1 weight"):
    jax.jit(lambda s: mpc.solve(swapped, s, cfg, params, jax.random.PRNGKey(0)))(state)
  wrong = costs.UserTerm("bad", lambda traj, phases: traj)
  cfg_bad = mpc.MPCConfig(cost=costs.CostConfig(user_terms=(wrong,)))
  with pytest.raises(ValueError, match="user term 'bad': fn must return shape"):
    jax.eval_shape(
      lambda s: mpc.solve(
        model, s, cfg_bad, mpc.default_params(model, cfg_bad), jax.random.PRNGKey(0)
      ),
      state,
    )
  with pytest.raises(ValueError, match="cost_weights: expected shape"):
    jax.eval_shape(
      lambda s: mpc.solve(
        model, s, cfg, params._replace(cost_weights=jnp.ones(3)), jax.random.PRNGKey(0)
      ),
      state,
    )


def test_control_subspace_solves_the_reduced_qp_exactly():
  rng = np.random.default_rng(7)
  cfg = mpc.MPCConfig(n_candidates=8, iterations=300)
  params = mpc.qp_params()
  solve = jax.jit(lambda p, k: mpc.solve_problem(p, cfg, params, k))
  for r, widen in ((2, 100.0), (1, 0.0), (1, 0.0), (1, 0.0)):
    h, g, c, lo, hi = _random_box_qp(rng)
    lo, hi = lo - widen, hi + widen
    u = lo.size
    b = np.linalg.qr(rng.normal(size=(u, r)))[0]
    a = 0.5 * (lo + hi) + 0.1 * (hi - lo) * rng.uniform(-1, 1, u)  # the subspace's anchor
    prob = mpc.quadratic_problem(h, g, c, lo, hi, starts=a[None])._replace(
      directions=jnp.asarray(b, jnp.float32)
    )
    sol = solve(prob, jax.random.PRNGKey(r))
    v = np.asarray(sol.control_weights, np.float64)
    # the reference: min over z of J(a + B z), on the interval the box leaves (r = 1)
    hz, gz = b.T @ h @ b, b.T @ (h @ a + g)
    z = -np.linalg.solve(hz, gz)
    if r == 1:
      with np.errstate(divide="ignore"):
        ends = np.stack([(lo - a) / b[:, 0], (hi - a) / b[:, 0]])
      zlo, zhi = np.max(np.min(ends, 0)), np.min(np.max(ends, 0))
      z = np.clip(z, zlo, zhi)
    ref = a + b @ z
    j = lambda x: x @ h @ x + 2 * g @ x + c
    print(
      f"r={r}: J ours {j(v):.6g}, reduced optimum {j(ref):.6g}, "
      f"off-subspace {np.linalg.norm(v - a - b @ (b.T @ (v - a))):.2e}"
    )
    assert np.all(v >= lo - 1e-5) and np.all(v <= hi + 1e-5)
    assert abs(j(v) - j(ref)) <= 1e-3 * abs(j(ref)) + 1e-4
    np.testing.assert_allclose(v, ref, atol=2e-3 * np.max(hi - lo))
  # r = all control weights: the same optimum as the free solver
  h, g, c, lo, hi = _random_box_qp(rng)
  full = mpc.quadratic_problem(h, g, c, lo, hi)
  free = solve(full, jax.random.PRNGKey(0))
  sub = solve(full._replace(directions=jnp.eye(lo.size, dtype=jnp.float32)), jax.random.PRNGKey(0))
  np.testing.assert_allclose(sub.cost, free.cost, rtol=1e-4)


def test_control_subspace_from_the_prior_and_its_errors():
  model = _model(False)
  state = _state(False)
  cfg = mpc.MPCConfig(control_subspace=1, n_candidates=4, iterations=20)
  params = mpc.default_params(model, cfg)
  prob = mpc.prepare(model, state, cfg, params)
  iu = mpc.control_weight_indices(model, cfg)
  cov = np.asarray(model.weight_cov)[np.ix_(iu, iu)]
  top = np.linalg.eigh(cov)[1][:, -1]
  assert prob.directions.shape == (iu.size, 1)
  assert abs(abs(float(np.asarray(prob.directions)[:, 0] @ top)) - 1.0) < 1e-4
  res = mpc.solve(model, state, cfg, params, jax.random.PRNGKey(0))
  v = np.asarray(res.control_weights)
  mu = np.asarray(prob.control_mean)
  lo, hi = np.asarray(prob.lower), np.asarray(prob.upper)
  assert np.all(v >= lo - 1e-6) and np.all(v <= hi + 1e-6) and np.all(np.isfinite(res.command))
  inside = (v > lo + 1e-6) & (v < hi - 1e-6)
  if inside.all():  # no bound active: exactly on the line through the posterior mean
    resid = (v - mu) - top * (top @ (v - mu))
    assert np.linalg.norm(resid) < 1e-4 * max(np.linalg.norm(v - mu), 1e-3)
  with pytest.raises(ValueError, match="control_subspace"):
    mpc.MPCConfig(control_subspace=-1)
  with pytest.raises(ValueError, match="control_subspace: at most"):
    mpc.validate(model, mpc.MPCConfig(control_subspace=iu.size + 1))
  from mpipjax.export import freeze

  with pytest.raises(ValueError, match="control_subspace"):
    freeze(model, mpc_config=cfg)


# ---- staying where the data are: the Mahalanobis term and the trust region ---------------


def _np_precision(model, iu, floor, ridge):
  """NumPy float64 reference of ``costs.control_prior``."""
  cov = np.asarray(model.weight_cov, np.float64)[np.ix_(iu, iu)]
  lam, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
  lam = np.maximum(lam, 0.0)
  top = lam[-1]
  lam = np.maximum(lam, floor * top) + ridge * top
  return np.asarray(model.weight_mean, np.float64)[iu], (vecs / lam) @ vecs.T


def test_mahalanobis_term_value_gradient_and_scale(x64):
  model = _model(True)
  state = _state(True)
  cfg = mpc.MPCConfig()
  iu = mpc.control_weight_indices(model, cfg)
  i = cfg.cost.term_names.index(costs.CONTROL_MAHALANOBIS)
  lo, hi = np.asarray(model.weight_lo)[iu], np.asarray(model.weight_hi)[iu]
  rng = np.random.default_rng(0)
  value = jax.jit(lambda p, v: mpc.term_values(mpc.prepare(model, state, cfg, p), cfg, v)[i])
  grad = jax.jit(jax.grad(value, argnums=1))
  for floor, ridge in ((1e-3, 0.0), (0.0, 1e-2), (0.1, 0.05)):
    params = mpc.default_params(model, cfg, mahalanobis_floor=floor, mahalanobis_ridge=ridge)
    mu, prec = _np_precision(model, iu, floor, ridge)
    for _ in range(3):
      v = lo + (hi - lo) * rng.uniform(size=iu.size)
      np.testing.assert_allclose(value(params, v), (v - mu) @ prec @ (v - mu), rtol=1e-8)
      g = np.asarray(grad(params, v))
      h = 1e-6 * (hi - lo)
      fd = np.array(
        [
          (
            value(params, v + h[k] * np.eye(iu.size)[k])
            - value(params, v - h[k] * np.eye(iu.size)[k])
          )
          / (2 * h[k])
          for k in range(iu.size)
        ]
      )
      np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8 * np.abs(g).max())
    np.testing.assert_allclose(value(params, mu), 0.0, atol=1e-9)
  # weight 0 by default; scale = the number of control weights
  params = mpc.default_params(model, cfg)
  assert float(params.cost_weights[i]) == 0.0
  assert float(params.term_scales[i]) == iu.size
  # a weight vector naming it
  w = costs.weight_vector(cfg.cost, {"control_mahalanobis": 2.0})
  assert float(w[i]) == 2.0 and float(w.sum()) == 2.0


def test_the_control_prior_of_a_fitted_model_is_decomposed_once_not_in_every_tick(x64):
  # a fitted model is a constant of the compiled tick: its eigendecomposition runs while tracing
  # (an eigh per tick cost ~30 us of a ~400 us MPIP tick on a CPU); a traced model keeps it
  model = _model(True)
  iu = mpc.control_weight_indices(model, mpc.MPCConfig())
  fn = lambda f, r: costs.control_prior(model, iu, f, r)[1]
  assert "eigh" not in str(jax.make_jaxpr(fn)(1e-3, 0.0))
  mu, prec = _np_precision(model, iu, 1e-3, 0.0)
  np.testing.assert_allclose(
    jax.jit(fn)(1e-3, 0.0), prec, rtol=1e-9, atol=1e-12 * np.abs(prec).max()
  )
  traced = lambda cov, f: costs.control_prior(model._replace(weight_cov=cov), iu, f, 0.0)[1]
  assert "eigh" in str(jax.make_jaxpr(traced)(model.weight_cov, 1e-3))
  # the control subspace's directions come from the same decomposition, once
  dirs = lambda: mpc.principal_control_directions(model, iu, 2)
  assert "eigh" not in str(jax.make_jaxpr(dirs)())


def test_large_mahalanobis_weight_pulls_the_solution_to_the_prior_mean():
  model = _model(False)
  state = _state(False)
  cfg = mpc.MPCConfig()
  iu = mpc.control_weight_indices(model, cfg)
  mu, prec = _np_precision(model, iu, 1e-3, 0.0)
  solve = _solver(False)
  dist = []
  for w in (0.0, 1.0, 1e4):
    params = mpc.default_params(
      model, cfg, {"knee_force_reduction": 1.0, "control_change": 0.0, "control_mahalanobis": w}
    )
    v = np.asarray(solve(state, params, jax.random.PRNGKey(0)).control_weights, np.float64)
    dist.append(float(np.sqrt((v - mu) @ prec @ (v - mu))))
  print("Mahalanobis distance of the solution from mu_c, weights 0, 1, 1e4:", dist)
  assert dist[0] > dist[1] > dist[2]
  assert dist[2] < 0.02 * dist[0] and dist[2] < 0.05


def _trust_problem(model, cfg, state, radius):
  params = mpc.default_params(
    model, cfg, {"knee_force_reduction": 1.0, "control_change": 0.0}, trust_region=radius
  )
  return mpc.prepare(model, state, cfg, params), params


def test_trust_region_projection_lands_in_ellipsoid_and_box_and_is_idempotent(x64):
  model = _model(True)
  state = _state(True)
  cfg = mpc.MPCConfig(use_trust_region=True)
  iu = mpc.control_weight_indices(model, cfg)
  mu, prec = _np_precision(model, iu, 1e-3, 0.0)
  rng = np.random.default_rng(3)
  for radius in (0.5, 2.0, 6.0):
    prob, _ = _trust_problem(model, cfg, state, radius)
    lo, hi = np.asarray(prob.lower), np.asarray(prob.upper)
    span = hi - lo
    # points inside the box, and far outside it
    pts = np.concatenate(
      [lo + span * rng.uniform(size=(20, iu.size)), mu + 3 * span * rng.normal(size=(20, iu.size))]
    )
    feas = jax.jit(lambda v: mpc._feasible(prob, v))
    out = np.asarray(feas(pts))
    r = np.sqrt(np.einsum("ku,uv,kv->k", out - mu, prec, out - mu))
    assert np.all(r <= radius * (1 + 1e-9)), r.max()
    assert np.all(out >= lo) and np.all(out <= hi)
    np.testing.assert_allclose(feas(out), out, rtol=0, atol=1e-12 * span.max())  # idempotent
    inside = mu + 0.3 * (out - mu)  # strictly inside both: untouched
    np.testing.assert_array_equal(feas(inside), inside)
    # the ellipsoid projection alone is the exact Euclidean projection in z = v / span
    # coordinates: a NumPy reference by bisection on the multiplier
    tr = prob.trust
    proj = np.asarray(jax.jit(lambda v: mpc.project_ellipsoid(tr, v))(pts))
    s = np.asarray(tr.scale)
    m = s[:, None] * prec * s[None, :]
    d, q = np.linalg.eigh(m)
    for x, p in zip(pts, proj):
      y = q.T @ ((x - mu) / s)
      if d @ y**2 <= radius**2:
        np.testing.assert_array_equal(p, x)
        continue
      a, b = 0.0, 1.0
      while np.sum(d * (y / (1 + b * d)) ** 2) > radius**2:
        b *= 2
      for _ in range(200):
        c = 0.5 * (a + b)
        a, b = (c, b) if np.sum(d * (y / (1 + c * d)) ** 2) > radius**2 else (a, c)
      ref = mu + s * (q @ (y / (1 + b * d)))
      np.testing.assert_allclose(p, ref, rtol=0, atol=1e-9 * span.max())


def test_trust_region_solve_stays_inside_and_a_huge_radius_changes_nothing(x64):
  model = _model(True)
  state = _state(True)
  small = dict(n_candidates=6, iterations=60)
  cfg = mpc.MPCConfig(use_trust_region=True, **small)
  free_cfg = mpc.MPCConfig(**small)
  iu = mpc.control_weight_indices(model, cfg)
  mu, prec = _np_precision(model, iu, 1e-3, 0.0)
  key = jax.random.PRNGKey(0)
  _, free_params = _trust_problem(model, free_cfg, state, 0.0)
  free = mpc.solve(model, state, free_cfg, free_params, key)
  v_free = np.asarray(free.control_weights)
  r_free = float(np.sqrt((v_free - mu) @ prec @ (v_free - mu)))
  solve = jax.jit(lambda p: mpc.solve(model, state, cfg, p, key))  # one program for every radius
  for radius in (0.5 * r_free, 0.0, 1e6):
    _, params = _trust_problem(model, cfg, state, radius)
    res = solve(params)
    v = np.asarray(res.control_weights)
    if radius == 0.5 * r_free:
      eager = mpc.solve(model, state, cfg, params, key)  # jit == no jit (the active bound)
      np.testing.assert_allclose(eager.control_weights, v, rtol=1e-10, atol=1e-12)
      np.testing.assert_allclose(eager.cost, res.cost, rtol=1e-10)
      r = float(np.sqrt((v - mu) @ prec @ (v - mu)))
      assert r <= radius * (1 + 1e-9) and r > 0.9 * radius  # the bound is active
      assert float(res.cost) > float(free.cost)
      assert np.all(v >= np.asarray(model.weight_lo)[iu]) and np.all(
        v <= np.asarray(model.weight_hi)[iu]
      )
    else:  # 0 = off, or a radius no iterate reaches: the box-only solution
      np.testing.assert_allclose(v, v_free, rtol=0, atol=1e-8 * np.abs(v_free).max())
      np.testing.assert_allclose(res.cost, free.cost, rtol=1e-10)
  assert np.isfinite(float(res.stats.projected_gradient_norm))


def test_trust_region_and_mahalanobis_weight_are_traced_numbers_one_program():
  model = _model(False)
  state = _state(False)
  cfg = mpc.MPCConfig(use_trust_region=True, n_candidates=4, iterations=20)
  traces = []

  @jax.jit
  def run(params):
    traces.append(1)
    return mpc.solve(model, state, cfg, params, jax.random.PRNGKey(0))

  i = cfg.cost.term_names.index(costs.CONTROL_MAHALANOBIS)
  base = mpc.default_params(model, cfg, trust_region=2.0)
  outs = []
  for over in (
    dict(),
    dict(cost_weights=base.cost_weights.at[i].set(5.0)),
    dict(trust_region=0.7),
    dict(trust_region=0.0),
    dict(mahalanobis_floor=0.1, mahalanobis_ridge=0.01),
  ):
    outs.append(run(base._replace(**{k: jnp.asarray(v, jnp.float32) for k, v in over.items()})))
  assert len(traces) == 1, "changing the Mahalanobis weight / trust region recompiled"
  assert all(np.isfinite(float(o.cost)) for o in outs)
  assert not np.allclose(outs[0].control_weights, outs[1].control_weights)
  # a batch of radii is one vmap
  radii = jnp.asarray([0.5, 1.0, 3.0], jnp.float32)
  batch = jax.jit(
    jax.vmap(
      lambda r: mpc.solve(model, state, cfg, base._replace(trust_region=r), jax.random.PRNGKey(0))
    )
  )(radii)
  assert batch.cost.shape == (3,) and np.all(np.isfinite(np.asarray(batch.cost)))
  assert float(batch.cost[2]) <= float(batch.cost[0]) + 1e-6 * abs(float(batch.cost[0]))


def test_trust_region_and_mahalanobis_config_keys_and_errors():
  from mpipjax import config

  model = _model(False)
  cfg = config.load(
    None,
    [
      "mpc.trust_region=1.5",
      "mpc.mahalanobis_floor=0.01",
      "mpc.cost.weights.control_mahalanobis=0.3",
    ],
  )
  mcfg, params = cfg.mpc.build(model)
  assert mcfg.use_trust_region and float(params.trust_region) == 1.5
  assert float(params.mahalanobis_floor) == pytest.approx(0.01)
  i = mcfg.cost.term_names.index(costs.CONTROL_MAHALANOBIS)
  assert float(params.cost_weights[i]) == pytest.approx(0.3)
  default_cfg, default_params = config.load(None).mpc.build(model)
  assert not default_cfg.use_trust_region and float(default_params.trust_region) == 0.0
  assert float(default_params.cost_weights[i]) == 0.0
  for key, value, match in (
    ("mpc.trust_region", "-1.0", r"mpc\.trust_region: expected a value >= 0"),
    ("mpc.mahalanobis_floor", "2.0", r"mpc\.mahalanobis_floor: expected a number in \[0, 1\]"),
    ("mpc.mahalanobis_ridge", "-0.1", r"mpc\.mahalanobis_ridge: expected a value >= 0"),
    ("mpc.cost.weights.control_mahalanobis", "-1.0", r"control_mahalanobis"),
  ):
    with pytest.raises(ValueError, match=match):
      config.load(None, [f"{key}={value}"])
  with pytest.raises(ValueError, match=r"trust_region: a radius > 0 .* needs MPCConfig\(use_trust"):
    mpc.default_params(model, mpc.MPCConfig(), trust_region=1.0)
  with pytest.raises(ValueError, match="trust_region: expected >= 0"):
    mpc.default_params(model, mpc.MPCConfig(use_trust_region=True), trust_region=-1.0)
  with pytest.raises(ValueError, match="mahalanobis_floor: expected in"):
    mpc.default_params(model, mpc.MPCConfig(), mahalanobis_floor=1.5)
  with pytest.raises(ValueError, match="use_trust_region: expected a bool"):
    mpc.MPCConfig(use_trust_region=1)
