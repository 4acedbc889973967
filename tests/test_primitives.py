import numpy as np
import pytest

from mpipjax import synthetic
from mpipjax.basis import BasisConfig, make_basis
from mpipjax.data import Demonstrations
from mpipjax.primitives import FitConfig, fit, reconstruction_report


def test_fit_recovers_exact_basis_weights(x64):
  # Demonstrations that lie exactly in the span of the basis are fitted exactly.
  cfg = FitConfig(basis=BasisConfig("gaussian", 6), ridge=0.0)
  b = make_basis(cfg.basis)
  rng = np.random.default_rng(0)
  true_w = rng.normal(size=(5, 7, 6))
  trajs = [np.asarray(b(np.linspace(0, 1, 50 + 3 * n))) @ true_w[n].T for n in range(5)]
  model = fit(Demonstrations(synthetic.SCHEMA, tuple(trajs), 100.0), cfg)
  np.testing.assert_allclose(model.demo_weights, true_w.reshape(5, -1), atol=1e-8)
  np.testing.assert_allclose(model.weight_mean, true_w.reshape(5, -1).mean(0), atol=1e-8)
  assert np.all(np.asarray(model.reconstruction_rmse) < 1e-8)
  # Bounds are the per-weight min/max over demonstrations.
  np.testing.assert_allclose(model.weight_lo, true_w.reshape(5, -1).min(0), atol=1e-8)
  np.testing.assert_allclose(model.weight_hi, true_w.reshape(5, -1).max(0), atol=1e-8)
  # A perfect fit still gets a positive noise floor.
  assert np.all(np.asarray(model.observation_noise) > 0)


def test_fit_prior_and_noise(x64):
  demos = synthetic.cyclic_demos(25, noise=0.02)
  model = fit(
    demos, FitConfig(basis=BasisConfig("vonmises", 12), noise_factor=2.0, bound_margin=0.1)
  )
  w = np.asarray(model.demo_weights)
  assert w.shape == (25, 7 * 12)
  cov = np.asarray(model.weight_cov)
  np.testing.assert_allclose(cov, cov.T)
  assert np.linalg.eigvalsh(cov).min() > 0  # shrinkage makes it positive definite
  # Phase-velocity prior: 1 / (T_n - 1) per sample.
  v = 1.0 / (demos.lengths - 1.0)
  np.testing.assert_allclose(model.phase_velocity_mean, v.mean())
  np.testing.assert_allclose(model.phase_velocity_var, v.var(ddof=1))
  # Noise is residual MSE times the factor; residual of a 2%-noise channel is about 2% of scale.
  rmse = reconstruction_report(model)
  assert set(rmse) == set(demos.schema.names)
  np.testing.assert_allclose(
    model.observation_noise, 2.0 * np.asarray(model.reconstruction_rmse) ** 2
  )
  heel_scale = max(np.abs(t[:, 0]).max() for t in demos.trajectories)
  assert 0.005 * heel_scale < rmse["heel_force"] < 0.05 * heel_scale
  span = w.max(0) - w.min(0)
  np.testing.assert_allclose(model.weight_lo, w.min(0) - 0.1 * span)


def test_fit_rejects_short_demos():
  demos = synthetic.cyclic_demos(3, mean_length=10)
  with pytest.raises(ValueError, match="basis needs at least 20"):
    fit(demos, FitConfig(basis=BasisConfig("gaussian", 20)))


@pytest.mark.parametrize(
  "kwargs, match",
  [
    (dict(ridge=-1.0), "ridge"),
    (dict(noise_factor=0.0), "noise_factor"),
    (dict(basis="gaussian"), "basis"),
  ],
)
def test_bad_fit_config(kwargs, match):
  with pytest.raises(ValueError, match=match):
    FitConfig(**kwargs)
