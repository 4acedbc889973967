"""Filter throughput: the paper's equations in NumPy (a Python loop over members, as intprim
does) vs our jitted filter (one) vs our filter vmapped over a batch.

E = 60 members, D = 8 channels, 10 basis functions each (W = 80), stochastic update.
Writes experiments/results/bench_enkf_<backend>.json (under the current directory) or --out and
prints ratios measured in this run.

    mpipjax bench enkf                          # CPU: batch 1024
    python experiments/bench_enkf.py            # the same
    python experiments/bench_enkf.py --batch 1024 16384   # e.g. on a GPU
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import enkf, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.bench import result_path
from mpipjax.data import Channel, Demonstrations, Schema
from mpipjax.primitives import FitConfig, fit

E, D, NB = 60, 8, 10


def make_model():
  base = synthetic.cyclic_demos(E, seed=0)
  schema = Schema(base.schema.channels + (Channel("knee_force_l", "latent", "N"),))
  rng = np.random.default_rng(1)
  trajs = tuple(
    np.concatenate([t, t[:, 4:5] * 0.8 + rng.normal(0, 5, (len(t), 1))], 1)
    for t in base.trajectories
  )
  return fit(
    Demonstrations(schema, trajs, base.sample_rate), FitConfig(basis=BasisConfig("gaussian", NB))
  )


class NumpyEnBIP:
  """The paper's Eq. 4-9 written plainly: Python loops over the ensemble members."""

  def __init__(self, model, rng):
    self.centers = np.asarray(model.basis.centers, np.float64)
    self.width = float(model.basis.width)
    self.r = np.diag(np.asarray(model.observation_noise, np.float64))
    w = np.asarray(model.demo_weights, np.float64)
    self.x = np.concatenate(
      [np.zeros((E, 1)), np.full((E, 1), float(model.phase_velocity_mean)), w], axis=1
    )
    self.rng = rng
    self.q = 1e-10

  def basis(self, phi):
    return np.exp(-((phi - self.centers) ** 2) / (2 * self.width**2))

  def h(self, x):
    f = self.basis(x[0])
    return np.array([f @ x[2 + d * NB : 2 + (d + 1) * NB] for d in range(D)])

  def step(self, y):
    for j in range(E):  # predict each member
      x = self.x[j]
      a = self.rng.standard_normal()
      x[0] = x[0] + x[1] + np.sqrt(self.q) * a / 2
      x[1] = x[1] + np.sqrt(self.q) * a
      if x[0] >= 1.0:
        x[0] -= 1.0
    hx = np.stack([self.h(self.x[j]) for j in range(E)], axis=1)  # (D, E)
    xs = self.x.T  # (S, E)
    a = xs - xs.mean(axis=1, keepdims=True)
    ha = hx - hx.mean(axis=1, keepdims=True)
    s = ha @ ha.T / (E - 1) + self.r
    k = a @ ha.T @ np.linalg.inv(s) / (E - 1)
    for j in range(E):  # perturbed-observation update per member
      y_j = y + np.sqrt(np.diag(self.r)) * self.rng.standard_normal(D)
      self.x[j] = self.x[j] + k @ (y_j - hx[:, j])


def timed(fn, repeats=3):
  best = np.inf
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    best = min(best, time.perf_counter() - t0)
  return best


def parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(
    prog="mpipjax bench enkf", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
  )
  ap.add_argument("--steps", type=int, default=200, help="filter steps per sequence")
  ap.add_argument("--numpy-steps", type=int, default=100)
  ap.add_argument("--batch", type=int, nargs="+", default=[1024])
  ap.add_argument("--out", default=None)
  return ap


def main(argv=None):
  args = parser().parse_args(argv)

  model = make_model()
  params = enkf.default_params(model)
  obs = np.concatenate([synthetic.stream(3, seed=2)[0], np.zeros((300, 1))], 1)[: args.steps]
  obs[:, 4:] = np.nan  # latent channels and control unobserved
  mask = np.isfinite(obs)
  backend = jax.default_backend()
  device = str(jax.devices()[0].device_kind)
  load_start = os.getloadavg()
  results = dict(
    load_average_start=load_start,
    backend=backend,
    device=device,
    E=E,
    D=D,
    n_basis=NB,
    steps=args.steps,
    cpu=platform.processor() or platform.machine(),
    jax=jax.__version__,
  )

  # (a) NumPy, loop over members.
  ref = NumpyEnBIP(model, np.random.default_rng(0))
  y0 = np.nan_to_num(obs)
  t0 = time.perf_counter()
  for t in range(args.numpy_steps):
    ref.step(y0[t])  # every channel observed: the paper's loop has no masks
  numpy_rate = args.numpy_steps / (time.perf_counter() - t0)
  results["numpy_loop_steps_per_s"] = numpy_rate

  # (b) one jitted filter.
  state0 = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
  run = jax.jit(lambda s, o, m, k: enkf.filter(model, params, s, o, m, k)[0].ensemble)
  o, m = jnp.asarray(obs), jnp.asarray(mask)
  t0 = time.perf_counter()
  jax.block_until_ready(run(state0, o, m, jax.random.PRNGKey(1)))
  results["single_compile_s"] = time.perf_counter() - t0
  single = args.steps / timed(lambda: run(state0, o, m, jax.random.PRNGKey(1)))
  results["single_steps_per_s"] = single

  # (b') one step per call from Python: enkf.step jitted as is (state and diagnostics in and
  # out), and the fused online step (enkf.online: constants baked in, 4 arrays in, 3 out).
  obs_t = [jax.device_put(o[t]) for t in range(args.steps)]
  mask_t = [jax.device_put(m[t]) for t in range(args.steps)]
  plain = jax.jit(lambda s, y, mm, k: enkf.step(model, params, s, y, mm, k))
  keys_t = list(jax.random.split(jax.random.PRNGKey(3), args.steps))
  jax.block_until_ready(plain(state0, obs_t[0], mask_t[0], keys_t[0]))

  def per_call_plain():
    s = state0
    for t in range(args.steps):
      s, _ = plain(s, obs_t[t], mask_t[t], keys_t[t])
    return s.ensemble

  online = enkf.online(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
  e0 = online.ensemble
  jax.block_until_ready(online.step(jnp.array(e0), online.key, obs_t[0], mask_t[0]))

  def per_call_online():
    e, k = jnp.array(e0), online.key
    for t in range(args.steps):
      e, k, _ = online.step(e, k, obs_t[t], mask_t[t])
    return e

  # the same stream with its random draws made 64 steps ahead (enkf.online_stream)
  stream = enkf.online_stream(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
  stream.step(obs_t[0], mask_t[0])

  def per_call_stream():
    for t in range(args.steps):
      stream.step(obs_t[t], mask_t[t])
    return stream.ensemble

  results["step_call_us"] = 1e6 * timed(per_call_plain, repeats=5) / args.steps
  results["online_step_call_us"] = 1e6 * timed(per_call_online, repeats=5) / args.steps
  results["stream_step_call_us"] = 1e6 * timed(per_call_stream, repeats=5) / args.steps
  results["stream_vs_numpy_loop"] = (1e6 / results["stream_step_call_us"]) / numpy_rate
  results["stream_vs_online"] = results["online_step_call_us"] / results["stream_step_call_us"]
  results["in_scan_step_us"] = 1e6 / single
  results["online_vs_numpy_loop"] = (1e6 / results["online_step_call_us"]) / numpy_rate
  results["online_call_vs_in_scan"] = results["online_step_call_us"] / results["in_scan_step_us"]

  # (c) vmapped batches.
  batched = jax.jit(jax.vmap(lambda k: enkf.filter(model, params, state0, o, m, k)[0].ensemble))
  for b in args.batch:
    keys = jax.random.split(jax.random.PRNGKey(2), b)
    jax.block_until_ready(batched(keys))
    rate = b * args.steps / timed(lambda: batched(keys), repeats=2)
    results[f"batch{b}_steps_per_s"] = rate

  print(f"backend {backend} ({device}); E={E}, D={D}, {NB} basis functions each")
  print(f"(a) NumPy loop over members : {numpy_rate:12.0f} filter steps/s   1.0x")
  print(f"(b) jitted single filter    : {single:12.0f} filter steps/s {single / numpy_rate:6.1f}x")
  for key, label in (
    ("step_call_us", "enkf.step jitted, per call"),
    ("online_step_call_us", "enkf.online step, per call"),
    ("stream_step_call_us", "enkf.online_stream, per call"),
  ):
    rate = 1e6 / results[key]
    print(
      f"(b') {label:26s}: {rate:11.0f} filter steps/s {rate / numpy_rate:6.1f}x ({results[key]:.1f} us per call; in scan {results['in_scan_step_us']:.1f} us)"
    )
  for b in args.batch:
    r = results[f"batch{b}_steps_per_s"]
    print(f"(c) vmapped batch of {b:<6d} : {r:12.0f} filter steps/s {r / numpy_rate:6.1f}x")
  results["load_average_end"] = os.getloadavg()
  print(f"load average {load_start[0]:.1f} -> {results['load_average_end'][0]:.1f} (1 min)")
  out = result_path(args.out, f"bench_enkf_{backend}.json")
  with open(out, "w") as f:
    json.dump(results, f, indent=1)
  print("wrote", out)
