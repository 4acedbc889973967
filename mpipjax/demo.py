"""A short end-to-end demo on synthetic gait-like strides (no simulator needed).

Fits an interaction primitive to synthetic strides, then filters a held-out walk observing only
the sensor channels and prints how well the phase and the unobserved (latent) knee force are
tracked and forecast as more of the stride is seen.

    python -m mpipjax.demo
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import enkf, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.primitives import FitConfig, fit, reconstruction_report


def run(n_demos: int = 40, seed: int = 0) -> dict:
  demos = synthetic.cyclic_demos(n_demos, seed=seed)
  model = fit(demos, FitConfig(basis=BasisConfig("vonmises", 12)))
  observed = np.array([g == "observed" for g in model.layout.groups])
  knee = model.layout.index("knee_force")
  obs, true_phase = synthetic.stream(2, seed=seed + 1, offset=0.03)
  mask = np.broadcast_to(observed, obs.shape)
  params = enkf.default_params(model)
  state0 = enkf.init(model, enkf.FilterConfig(update="sqrt"), params, jax.random.PRNGKey(seed))
  states, diag = jax.jit(lambda o, m: enkf.filter(model, params, state0, o, m, method="sqrt"))(
    jnp.asarray(obs), mask
  )
  phase_err = np.abs((np.asarray(diag.phase_mean) - true_phase + 0.5) % 1 - 0.5)
  rows = []
  for n in (10, 30, 50, 70):
    s, _ = enkf.filter(model, params, state0, jnp.asarray(obs[:n]), mask[:n], method="sqrt")
    ahead = jnp.linspace(0, 0.2, 11)
    mean, var = enkf.forecast(model, s, ahead)
    future = obs[n - 1 + np.round(np.asarray(ahead) * 99).astype(int), knee]
    rmse = float(np.sqrt(np.mean((np.asarray(mean[:, knee]) - future) ** 2)))
    rows.append((n, float(phase_err[n - 1]), rmse, float(np.sqrt(np.asarray(var[:, knee]).mean()))))
  return dict(fit_rmse=reconstruction_report(model), rows=rows)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  ap.add_argument("--demos", type=int, default=40)
  ap.add_argument("--seed", type=int, default=0)
  args = ap.parse_args(argv)
  out = run(args.demos, args.seed)
  print("Fit: RMS reconstruction error per channel")
  for name, err in out["fit_rmse"].items():
    print(f"  {name:14s} {err:10.4g}")
  print("Filtering a held-out walk from sensors only (knee force is latent):")
  print("  samples seen | phase error | knee forecast RMSE over next 0.2 phase | forecast sd")
  for n, pe, rmse, sd in out["rows"]:
    print(f"  {n:12d} | {pe:11.4f} | {rmse:33.1f} N | {sd:8.1f} N")


if __name__ == "__main__":
  main()
