"""Cost terms: names and weight vectors, quadrature nodes, symmetry, scales, errors."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax import costs, enkf, mpc, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.data import Channel, Demonstrations, Schema
from mpipjax.primitives import FitConfig, fit

ANKLE, INTACT = 3, 7


@functools.cache
def _two_ankle_model(x64: bool):
  """Synthetic strides plus an intact ankle: the prosthesis ankle half a cycle later, with its
  own amplitude per stride (so the symmetry term has something to fix)."""
  base = synthetic.cyclic_demos(20, seed=0)
  rng = np.random.default_rng(2)
  trajs = []
  for t in base.trajectories:
    phi = np.linspace(0.0, 1.0, len(t))
    intact = 0.15 * (1 + 0.1 * rng.normal()) * np.sin(2 * np.pi * (phi + 0.5 - 0.1)) - 0.01
    trajs.append(np.concatenate([t, intact[:, None]], axis=1))
  schema = Schema(base.schema.channels + (Channel("intact_ankle_angle", "observed", "rad"),))
  with jax.enable_x64(x64):
    return fit(
      Demonstrations(schema, tuple(trajs), base.sample_rate),
      FitConfig(basis=BasisConfig("vonmises", 8)),
    )


def _prior_state(model, phase):
  e = model.demo_weights.shape[0]
  ens = jnp.concatenate(
    [jnp.full((e, 1), phase), jnp.full((e, 1), 0.01), model.demo_weights], axis=1
  )
  return enkf.FilterState(ens, model.demo_weights)


def test_cost_dict_to_fixed_order_vector_and_back():
  user = costs.UserTerm("peak_toe", lambda traj, phases: traj[:, 1] ** 4)
  cfg = costs.CostConfig(user_terms=(user,), intact_ankle="intact_ankle_angle")
  assert cfg.term_names == costs.BUILTIN_TERMS + ("peak_toe",)
  w = costs.weight_vector(
    cfg, {"knee_force_reduction": 2.0, "peak_toe": 0.5, "ankle_symmetry": 1.0}
  )
  np.testing.assert_array_equal(w, [2.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.5])
  d = costs.as_dict(cfg, jnp.stack([w, 2 * w]))  # works on batches (ablations)
  np.testing.assert_array_equal(d["peak_toe"], [0.5, 1.0])
  assert list(d) == list(cfg.term_names)
  with pytest.raises(
    ValueError,
    match=r"unknown term\(s\) \['knee_reduce'\]; valid terms: "
    r"\['knee_force_reduction', 'muscle_force_reduction'",
  ):
    costs.weight_vector(cfg, {"knee_reduce": 1.0})
  with pytest.raises(ValueError, match="ankle_symmetry.*unavailable.*intact_ankle"):
    costs.weight_vector(costs.CostConfig(), {"ankle_symmetry": 1.0})
  with pytest.raises(ValueError, match="must be finite"):
    costs.weight_vector(cfg, {"peak_toe": np.nan})
  with pytest.raises(ValueError, match="duplicate or built-in term name 'control_change'"):
    costs.CostConfig(user_terms=(costs.UserTerm("control_change", user.fn),))
  with pytest.raises(ValueError, match="needs a callable"):
    costs.CostConfig(user_terms=(("x", 3.0),))
  with pytest.raises(ValueError, match="control: expected at least one"):
    costs.CostConfig(control=())
  with pytest.raises(ValueError, match="expected a last axis of 7 terms"):
    costs.as_dict(cfg, jnp.zeros(5))


def test_horizon_nodes_integrate_over_the_wrapped_or_clipped_horizon(x64):
  f = lambda p: np.cos(2 * np.pi * p) + 3 * p**2  # not periodic: the wrap matters
  antiderivative = lambda p: np.sin(2 * np.pi * p) / (2 * np.pi) + p**3
  for phase, length, cyclic in (
    (0.2, 0.3, True),
    (0.85, 0.4, True),
    (0.85, 0.4, False),
    (0.0, 1.0, True),
    (0.999, 1.0, False),
  ):
    nodes, w = costs.horizon_nodes(jnp.asarray(phase), jnp.asarray(length), cyclic, 8, 4)
    assert nodes.shape == w.shape == (64,)
    b = phase + length
    if cyclic:
      ref = antiderivative(min(b, 1.0)) - antiderivative(phase) + antiderivative(max(b - 1, 0))
      np.testing.assert_allclose(w.sum(), length, rtol=1e-12)
    else:
      ref = antiderivative(min(b, 1.0)) - antiderivative(phase)
      np.testing.assert_allclose(w.sum(), min(b, 1.0) - phase, rtol=1e-12, atol=1e-15)
    assert np.all((nodes >= 0) & (nodes <= 1))
    np.testing.assert_allclose(np.sum(w * f(np.asarray(nodes))), ref, rtol=1e-10, atol=1e-13)


def test_ankle_symmetry_term_equals_dense_reference_and_is_reduced_by_the_mpc(x64):
  model = _two_ankle_model(True)
  cfg = mpc.MPCConfig(cost=costs.CostConfig(intact_ankle="intact_ankle_angle"))
  params = mpc.default_params(model, cfg, {"ankle_symmetry": 1.0}, signal_horizon=0.5)
  state = _prior_state(model, 0.7)  # the horizon wraps past phase 1

  @jax.jit
  def run(state, params, v, grid):
    prob = mpc.prepare(model, state, cfg, params)
    sol = mpc.solve(model, state, cfg, params, jax.random.PRNGKey(0))
    at = lambda w, g: mpc.trajectories(model, prob, w, g)
    return (
      mpc.term_values(prob, cfg, v),
      sol,
      at(v, grid),
      at(v, grid + 0.5),
      at(prob.control_mean, grid),
      at(prob.control_mean, grid + 0.5),
      at(sol.control_weights, grid),
    )

  iu = mpc.control_weight_indices(model, cfg)
  lo, hi = np.asarray(model.weight_lo)[iu], np.asarray(model.weight_hi)[iu]
  v = lo + (hi - lo) * np.random.default_rng(0).uniform(size=len(iu))
  grid = np.linspace(0.7, 1.2, 40001)  # von Mises: periodic, no split needed at phase 1
  vals, sol, traj, traj_later, mean_now, mean_later, best_now = run(state, params, v, grid)
  sq = (np.asarray(traj)[:, ANKLE] - np.asarray(traj_later)[:, INTACT]) ** 2
  np.testing.assert_allclose(
    mpc.term_dict(cfg, vals)["ankle_symmetry"], np.trapezoid(sq, grid), rtol=1e-7
  )
  # Minimising it brings the prosthesis ankle closer to the intact ankle half a cycle later
  # (whose prediction also moves with v: compare the optimum's own value with the IP's).
  before = float(mpc.term_dict(cfg, sol.term_values)["ankle_symmetry"])
  ip = np.trapezoid((np.asarray(mean_now)[:, ANKLE] - np.asarray(mean_later)[:, INTACT]) ** 2, grid)
  print(f"∫ asymmetry²: IP mean {ip:.3g} rad² -> MPC {before:.3g} rad²")
  assert before < 0.8 * ip
  assert np.all(np.isfinite(np.asarray(best_now)))
  assert int(sol.stats.status) == mpc.STATUS_OK


def test_term_scales_are_prior_mean_squares_and_variances(x64):
  model = _two_ankle_model(True)
  cfg = costs.CostConfig(intact_ankle="intact_ankle_angle")
  scales = costs.as_dict(cfg, costs.term_scales(model, cfg))
  phi = np.linspace(0, 1, 200, endpoint=False)
  f = np.asarray(model.basis(phi))
  mu = np.asarray(model.weight_mean).reshape(8, 8)
  cov = np.asarray(model.weight_cov)
  var = lambda c: np.mean(
    np.einsum("gi,ij,gj->g", f, cov[c * 8 : (c + 1) * 8, c * 8 : (c + 1) * 8], f)
  )
  np.testing.assert_allclose(
    scales["knee_force_reduction"], np.mean((f @ mu[4]) ** 2) + var(4), rtol=1e-10
  )
  np.testing.assert_allclose(scales["knee_force_increase"], scales["knee_force_reduction"])
  np.testing.assert_allclose(
    scales["muscle_force_reduction"], np.mean((f @ mu[5]) ** 2) + var(5), rtol=1e-10
  )
  np.testing.assert_allclose(scales["ankle_symmetry"], var(ANKLE), rtol=1e-10)
  np.testing.assert_allclose(scales["control_change"], var(6), rtol=1e-10)


def test_resolve_names_channels_and_rejects_bad_ones():
  model = _two_ankle_model(True)  # only its (static) layout is used
  ch = costs.resolve(
    costs.CostConfig(
      knee_channels=("knee_force", "muscle_force"), intact_ankle="intact_ankle_angle"
    ),
    model.layout,
  )
  assert ch.knee == (4, 5) and ch.intact_ankle == INTACT and ch.control == (6,)
  with pytest.raises(
    ValueError,
    match=r"intact_ankle: unknown channel 'left_ankle'; valid "
    r"channels: \['heel_force'",
  ):
    costs.resolve(costs.CostConfig(intact_ankle="left_ankle"), model.layout)
  with pytest.raises(ValueError, match="muscle_channels: unknown channel"):
    costs.resolve(costs.CostConfig(muscle_channels=("vasti",)), model.layout)
  with pytest.raises(
    ValueError,
    match=r"control: channel 'ankle_angle' is in group 'observed'.*"
    r"\['ankle_offset'\]",
  ):
    costs.resolve(costs.CostConfig(control="ankle_angle"), model.layout)
