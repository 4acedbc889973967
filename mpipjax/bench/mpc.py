"""MPC solve speed and accuracy, side by side on the same problems:

  (a) SciPy SLSQP (the paper's solver) from the posterior mean, with the analytic gradient and
      with SciPy's default finite-difference gradient,
  (b) our jitted projected-gradient solver on one problem at a time, called from Python
      ("single": each call pays JAX's dispatch, ~15-30 us on a CPU) and one after the other
      inside one program ("sequential", ``lax.map``: the solve's own cost, as a control tick
      pays it), K = 1 and K = 32 candidates,
  (c) our solver vmapped over a batch of problems (default 1024),

each compared with the exact box-QP optimum (bounded-variable least squares, an active-set
method, on the Cholesky factor of the Hessian). Two families of problems, U = 8 control
weights each:

  mpc     the MPC problems of real control ticks: filter states along held-out synthetic
          walks (mpipjax.synthetic) and three convex costs (knee / muscle reduction with
          control-change penalties), built by ``mpc.prepare``;
  random  MPC-shaped random problems: random PSD Gram matrices, a random covariance and its
          Gaussian conditional, random boxes (as in tests/test_mpc.py).

Then the rate of one full MPIP control tick (filter update + MPC solve, ``controllers.mpip``)
compared with the paper's ~15 Hz.

Writes experiments/results/bench_mpc.json (+ bench_mpc.csv; under the current directory) or
--out (+ its .csv) and prints the ratios measured in this run. The CPU may be shared with other
jobs: the load average is recorded and printed.

    mpipjax bench mpc                         # ~2-4 min on 2 CPU cores
    python experiments/bench_mpc.py           # the same
    python experiments/bench_mpc.py --quick   # ~1 min
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import lsq_linear, minimize

from mpipjax import controllers, costs, enkf, mpc, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.bench import result_path
from mpipjax.primitives import FitConfig, fit

OBSERVED = [0, 1, 2, 3]
# (name, config): the fast solver with one start and with 32, and the Adam path (the default).
SOLVERS = (
  ("fista_k1", mpc.MPCConfig(optimizer="fista", n_candidates=1, iterations=30)),
  ("fista_k32", mpc.MPCConfig(optimizer="fista", n_candidates=32, iterations=30)),
  ("adam_k32", mpc.MPCConfig(optimizer="adam", n_candidates=32, iterations=200)),
)
COSTS = (
  {costs.KNEE_FORCE_REDUCTION: 1.0, costs.CONTROL_CHANGE: 0.1},
  {costs.MUSCLE_FORCE_REDUCTION: 1.0, costs.CONTROL_CHANGE: 0.1},
  {costs.KNEE_FORCE_REDUCTION: 1.0, costs.MUSCLE_FORCE_REDUCTION: 0.5, costs.CONTROL_CHANGE: 1.0},
)


def make_model():
  return fit(synthetic.cyclic_demos(20, seed=0), FitConfig(basis=BasisConfig("vonmises", 8)))


def mpc_problems(model, n: int, cfg: mpc.MPCConfig):
  """`n` box QPs from filter states along held-out walks, cycling through ``COSTS``."""
  fparams = enkf.default_params(model)
  state0 = enkf.init(model, enkf.FilterConfig(), fparams, jax.random.PRNGKey(0))

  @jax.jit
  def ensembles(obs, mask):
    def body(s, inp):
      s, _ = enkf.step(model, fparams, s, inp[0], inp[1], jax.random.PRNGKey(0), method="sqrt")
      return s, s.ensemble

    return jax.lax.scan(body, state0, (obs, mask))[1]

  walks = []  # the ensembles along each walk
  for i in range(int(np.ceil(n / 200))):
    obs, _ = synthetic.stream(2, seed=10 + i, offset=float(np.linspace(-0.03, 0.03, 7)[i % 7]))
    mask = np.zeros(obs.shape, bool)
    mask[:, OBSERVED] = True
    walks.append(np.asarray(ensembles(jnp.asarray(obs), jnp.asarray(mask))))
  ens = np.concatenate(walks)[:n]
  params = mpc.default_params(model, cfg)
  weights = np.stack(
    [np.asarray(costs.weight_vector(cfg.cost, COSTS[i % len(COSTS)])) for i in range(n)]
  )

  @jax.jit
  def build(e, w):
    p = params._replace(cost_weights=w)
    prob = mpc.prepare(model, enkf.FilterState(e, state0.prior_weights), cfg, p)
    return (*mpc.weighted_quadratic(prob, p), prob.lower, prob.upper, prob.starts)

  out = jax.vmap(build)(jnp.asarray(ens), jnp.asarray(weights))
  return [np.asarray(x, np.float64) for x in out]


def random_box_qp(rng: np.random.Generator, u: int = 8, x: int = 16, b: int = 8):
  """An MPC-shaped box QP ``(H, g, c, lo, hi)``: random PSD Gram matrices, a random covariance
  and its Gaussian conditional (the tests' exact-optimum checks draw the same problems).

  Cost `(a + B v)^T G_x (a + B v) + beta (v - mu_u)^T G_u (v - mu_u)`, `B = S_xu S_uu^{-1}`,
  `G_x` block-diagonal of `b x b` blocks; box `mu_u +- k sd_u` with random `k` (wide boxes leave
  the optimum interior).
  """
  m = rng.normal(size=(b, b))
  gram = np.kron(np.eye(x // b), m @ m.T / b)
  mu = rng.normal(size=u + x)
  a_ = rng.normal(size=(u + x, u + x))
  cov = a_ @ a_.T / (u + x) + 0.1 * np.eye(u + x)
  gain = cov[:x, x:] @ np.linalg.inv(cov[x:, x:])
  a = mu[:x] - gain @ mu[x:]
  mg = rng.normal(size=(u, u))
  gu = mg @ mg.T / u
  beta = 10 ** rng.uniform(-2, 0)
  hess = gain.T @ gram @ gain + beta * gu
  lin = gain.T @ gram @ a - beta * gu @ mu[x:]
  const = a @ gram @ a + beta * mu[x:] @ gu @ mu[x:]
  half = np.sqrt(np.diag(cov[x:, x:])) * rng.uniform(0.2, 3.0, u)
  return hess, lin, const, mu[x:] - half, mu[x:] + half


def random_problems(n: int, seed: int = 0, u: int = 8, x: int = 16, b: int = 8):
  """``n`` :func:`random_box_qp` problems, stacked, and their box centres as the starts."""
  rng = np.random.default_rng(seed)
  probs = [random_box_qp(rng, u, x, b) for _ in range(n)]
  hs, gs, cs, lo, hi = (np.stack([p[i] for p in probs]) for i in range(5))
  return [hs, gs, cs, lo, hi, (0.5 * (lo + hi))[:, None]]


def cost(h, g, c, v):
  return v @ h @ v + 2 * g @ v + c


def exact(h, g, c, lo, hi):
  """Exact box-QP optimum: BVLS on `||L^T v + L^{-1} g||^2`, `H + delta I = L L^T` (the ridge
  `delta = 1e-12 tr(H) / U` only makes singular MPC Hessians factorisable)."""
  fixed = lo == hi
  v = np.where(fixed, lo, 0.0)
  free = ~fixed
  hf = h[np.ix_(free, free)]
  hf = hf + 1e-12 * max(np.trace(hf) / max(free.sum(), 1), 1e-300) * np.eye(free.sum())
  gf = g[free] + h[np.ix_(free, fixed)] @ v[fixed]
  chol = np.linalg.cholesky(hf)
  res = lsq_linear(
    chol.T,
    -np.linalg.solve(chol, gf),
    bounds=(lo[free], hi[free]),
    method="bvls",
    tol=1e-15,
    lsq_solver="exact",
  )
  v[free] = res.x
  return v


def slsqp(h, g, c, lo, hi, x0, analytic: bool):
  fun = lambda v: cost(h, g, c, v)
  jac = (lambda v: 2 * (h @ v + g)) if analytic else None
  t0 = time.perf_counter()
  res = minimize(
    fun,
    np.clip(x0, lo, hi),
    jac=jac,
    method="SLSQP",
    bounds=list(zip(lo, hi)),
    options=dict(maxiter=200, ftol=1e-10),
  )
  return res.x, time.perf_counter() - t0


def gaps(h, g, c, v, v_star):
  """Relative `(J - J*) / |J*|` and absolute `J - J*` cost gaps (float64)."""
  j = np.array([cost(*p, x) for *p, x in zip(h, g, c, v)])
  js = np.array([cost(*p, x) for *p, x in zip(h, g, c, v_star)])
  return (j - js) / np.maximum(np.abs(js), 1e-12), j - js


def summarize(gap):
  rel, diff = gap
  return dict(
    gap_median=float(np.median(rel)),
    gap_max=float(np.max(rel)),
    gap_abs_max=float(np.max(diff)),
    **{"frac_gap_le_1e-4": float(np.mean(rel <= 1e-4))},
  )


def bench_family(name, probs, args, cfg, params):
  h, g, c, lo, hi, starts = probs
  n = len(c)
  print(f"\n[{name}] {n} problems, U = {h.shape[1]}; exact optimum by BVLS ...", flush=True)
  v_star = np.stack([exact(h[i], g[i], c[i], lo[i], hi[i]) for i in range(n)])
  at_bound = (np.isclose(v_star, lo, atol=1e-9) | np.isclose(v_star, hi, atol=1e-9)).sum(1)
  out = dict(
    n_problems=n,
    n_weights=int(h.shape[1]),
    active_bounds_mean=float(at_bound.mean()),
    frac_interior=float(np.mean(at_bound == 0)),
  )

  n_sl = min(args.slsqp, n)
  for analytic in (True, False):
    key = "slsqp_analytic_grad" if analytic else "slsqp_fd_grad"
    vs, ts = [], []
    for i in range(n_sl):
      v, t = slsqp(h[i], g[i], c[i], lo[i], hi[i], starts[i, 0], analytic)
      vs.append(v)
      ts.append(t)
    rel = gaps(h[:n_sl], g[:n_sl], c[:n_sl], np.stack(vs), v_star[:n_sl])
    out[key] = dict(
      n=n_sl,
      time_per_solve_s=float(np.mean(ts)),
      time_median_s=float(np.median(ts)),
      **summarize(rel),
    )

  dtype = np.dtype(jnp.asarray(0.0).dtype)
  host = [x.astype(dtype) for x in (h, g, c, lo, hi, starts)]
  keys = jax.random.split(jax.random.PRNGKey(0), n)
  n_single = min(args.single, n)
  batch = min(args.batch, n)
  # One problem per call, its arrays already on the device: solve + dispatch, no transfers.
  singles = [jax.device_put([x[i] for x in host] + [keys[i]]) for i in range(n_single)]
  inp = jax.device_put([x[:batch] for x in host] + [keys[:batch]])
  sl = out["slsqp_analytic_grad"]["time_per_solve_s"]
  for name, cfg in SOLVERS:
    one = functools.partial(_solve_weights, cfg=cfg, params=params)
    solve = jax.jit(one)
    jax.block_until_ready(solve(*singles[0]))  # compile
    vs, ts = [], []
    for _ in range(2):  # the second pass is timed (the first warms caches)
      vs, ts = [], []
      for x in singles:
        t0 = time.perf_counter()
        v = jax.block_until_ready(solve(*x))
        ts.append(time.perf_counter() - t0)
        vs.append(np.asarray(v, np.float64))
    rel = gaps(h[:n_single], g[:n_single], c[:n_single], np.stack(vs), v_star[:n_single])
    out[f"{name}_single"] = dict(
      n=n_single,
      K=cfg.n_candidates,
      iterations=cfg.iterations,
      optimizer=cfg.optimizer,
      time_per_solve_s=float(np.mean(ts)),
      time_median_s=float(np.median(ts)),
      **summarize(rel),
    )
    # vmapped over the batch; and one problem at a time inside one program (lax.map: no
    # batching, no Python dispatch): the solve's own cost, which a control tick pays
    programs = (
      ("vmapped", jax.jit(jax.vmap(one))),
      ("sequential", jax.jit(lambda *a, one=one: jax.lax.map(lambda x: one(*x), a))),
    )
    for mode, program in programs:
      t0 = time.perf_counter()
      jax.block_until_ready(program(*inp))
      compile_s = time.perf_counter() - t0
      best = np.inf
      for _ in range(3):
        t0 = time.perf_counter()
        v = jax.block_until_ready(program(*inp))
        best = min(best, time.perf_counter() - t0)
      rel = gaps(h[:batch], g[:batch], c[:batch], np.asarray(v, np.float64), v_star[:batch])
      out[f"{name}_{mode}"] = dict(
        n=batch,
        K=cfg.n_candidates,
        iterations=cfg.iterations,
        optimizer=cfg.optimizer,
        batch_time_s=best,
        time_per_solve_s=best / batch,
        compile_s=compile_s,
        **summarize(rel),
      )
    for mode in ("single", "sequential", "vmapped"):
      out[f"speedup_{name}_{mode}_vs_slsqp"] = sl / out[f"{name}_{mode}"]["time_per_solve_s"]
  return out


def _solve_weights(h, g, c, lo, hi, s, k, cfg, params):
  """`v*` of one box QP (the starts `s` truncated to one for K = 1: the posterior mean)."""
  s = s[:1] if cfg.n_candidates == 1 else s
  prob = mpc.quadratic_problem(h, g, c, lo, hi, s)
  return mpc.solve_problem(prob, cfg, params, k).control_weights


def bench_tick(model, ticks: int):
  """Rate of one full MPIP control tick: filter step + MPC solve, jitted, called per tick (the
  plain step with its whole state, and ``controllers.online``)."""
  obs, _ = synthetic.stream(4, seed=7, offset=0.01)
  mask = np.zeros(obs.shape, bool)
  mask[:, OBSERVED] = True
  obs = np.where(mask, obs, np.nan)
  out = {}
  fista = mpc.MPCConfig(optimizer="fista", iterations=30)
  for name, ctrl in (
    ("reactive_ip", controllers.reactive_ip(model)),
    ("mpip", controllers.mpip(model)),
    ("mpip_fista", controllers.mpip(model, fista)),
  ):
    step = jax.jit(ctrl.step)
    state = ctrl.init(jax.random.PRNGKey(0))
    o, m = jnp.asarray(obs), jnp.asarray(mask)
    # one vector per tick already on the device, as a sensor reading arrives (indexing a device
    # array inside the timed loop is an eager op per index: it cost more than the tick)
    o_t = [jax.device_put(obs[t]) for t in range(len(obs))]
    m_t = [jax.device_put(mask[t]) for t in range(len(obs))]
    state, cmd, _ = jax.block_until_ready(step(state, o_t[0], m_t[0]))  # compile
    ts = []
    for t in range(1, ticks + 1):
      a, b = o_t[t % len(o_t)], m_t[t % len(o_t)]
      t0 = time.perf_counter()
      state, cmd, _ = jax.block_until_ready(step(state, a, b))
      ts.append(time.perf_counter() - t0)
    # the same ticks through controllers.online (the state packed: 3 arrays cross, not ~25)
    on = controllers.online(ctrl, jax.random.PRNGKey(0))
    packed, _ = jax.block_until_ready(on.step(on.init(), o_t[0], m_t[0]))  # compile
    ts_online = []
    for t in range(1, ticks + 1):
      a, b = o_t[t % len(o_t)], m_t[t % len(o_t)]
      t0 = time.perf_counter()
      packed, cmd = jax.block_until_ready(on.step(packed, a, b))
      ts_online.append(time.perf_counter() - t0)
    run = jax.jit(lambda k, oo, mm: controllers.run(ctrl, k, oo, mm)[1])
    jax.block_until_ready(run(jax.random.PRNGKey(0), o[:ticks], m[:ticks]))
    t0 = time.perf_counter()
    jax.block_until_ready(run(jax.random.PRNGKey(0), o[:ticks], m[:ticks]))
    scan_s = (time.perf_counter() - t0) / ticks
    out[name] = dict(
      ticks=ticks,
      time_per_tick_s=float(np.mean(ts)),
      time_median_s=float(np.median(ts)),
      time_p99_s=float(np.quantile(ts, 0.99)),
      rate_hz=1.0 / float(np.mean(ts)),
      online_time_per_tick_s=float(np.mean(ts_online)),
      online_rate_hz=1.0 / float(np.mean(ts_online)),
      scan_time_per_tick_s=scan_s,
    )
  out["mpip"]["ratio_vs_paper_15hz"] = out["mpip"]["rate_hz"] / 15.0
  return out


def parser() -> argparse.ArgumentParser:
  ap = argparse.ArgumentParser(
    prog="mpipjax bench mpc", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
  )
  ap.add_argument("--quick", action="store_true", help="small run (~1 min)")
  ap.add_argument("--problems", type=int, default=1024, help="problems per family")
  ap.add_argument("--batch", type=int, default=1024, help="vmapped batch size")
  ap.add_argument("--slsqp", type=int, default=1024, help="problems solved by SLSQP")
  ap.add_argument("--single", type=int, default=512, help="problems solved one at a time")
  ap.add_argument("--problems-20", type=int, default=1024, help="problems with U = 20")
  ap.add_argument("--slsqp-20", type=int, default=256, help="U = 20 problems solved by SLSQP")
  ap.add_argument("--ticks", type=int, default=300, help="MPIP control ticks timed")
  ap.add_argument("--out", default=None)
  return ap


def main(argv=None):
  args = parser().parse_args(argv)
  if args.quick:
    args.problems, args.batch, args.slsqp, args.single, args.ticks = 256, 256, 64, 64, 60
    args.problems_20, args.slsqp_20 = 256, 32

  load = os.getloadavg()
  print(
    f"backend {jax.default_backend()}, {os.cpu_count()} CPU cores visible, load average "
    f"{load[0]:.1f} (shared machine: timings include contention)",
    flush=True,
  )
  t_start = time.perf_counter()
  model = make_model()
  cfg = mpc.MPCConfig()
  params = mpc.qp_params()
  results = dict(
    backend=jax.default_backend(),
    device=str(jax.devices()[0].device_kind),
    cpu=platform.processor() or platform.machine(),
    cpu_count=os.cpu_count(),
    load_average_start=load,
    jax=jax.__version__,
    dtype=str(jnp.asarray(0.0).dtype),
    quick=args.quick,
    solvers={
      name: dict(K=c.n_candidates, iterations=c.iterations, optimizer=c.optimizer)
      for name, c in SOLVERS
    },
    adam_learning_rate=[float(params.learning_rate), float(params.final_learning_rate)],
  )
  results["mpc"] = bench_family("mpc", mpc_problems(model, args.problems, cfg), args, cfg, params)
  results["random"] = bench_family("random", random_problems(args.problems), args, cfg, params)
  n20 = min(args.problems, args.problems_20)
  args20 = argparse.Namespace(**{**vars(args), "slsqp": min(args.slsqp, args.slsqp_20)})
  results["random20"] = bench_family(
    "random20", random_problems(n20, seed=1, u=20, x=40), args20, cfg, params
  )
  print("\n[tick] full control ticks ...", flush=True)
  results["tick"] = bench_tick(model, args.ticks)
  results["load_average_end"] = os.getloadavg()
  results["wall_s"] = time.perf_counter() - t_start

  rows = []
  print(
    f"\nshared CPU ({os.cpu_count()} cores, load {load[0]:.1f} -> "
    f"{results['load_average_end'][0]:.1f}: other jobs ran alongside); dtype "
    f"{results['dtype']}; times are means per solve (x = speed-up over SLSQP with the "
    f"analytic gradient); cost gap (J - J*) / |J*| to the exact optimum"
  )
  for fam in ("mpc", "random", "random20"):
    r = results[fam]
    print(
      f"[{fam}] {r['n_problems']} problems, U = {r['n_weights']}, mean active bounds "
      f"{r['active_bounds_mean']:.1f}, interior optima {100 * r['frac_interior']:.0f}%"
    )
    sl = r["slsqp_analytic_grad"]["time_per_solve_s"]
    labels = [
      ("slsqp_fd_grad", "SLSQP, finite-diff gradient"),
      ("slsqp_analytic_grad", "SLSQP, analytic gradient"),
    ]
    for name, c in SOLVERS:
      labels.append((f"{name}_single", f"{c.optimizer} K={c.n_candidates} T={c.iterations}, one"))
      labels.append(
        (f"{name}_sequential", f"{c.optimizer} K={c.n_candidates} T={c.iterations}, in-program")
      )
      labels.append(
        (
          f"{name}_vmapped",
          f"{c.optimizer} K={c.n_candidates} T={c.iterations}, x{r['n_problems']}",
        )
      )
    for key, label in labels:
      s = r[key]
      ratio = sl / s["time_per_solve_s"]
      med = f"(median {1e3 * s['time_median_s']:.3f})" if "time_median_s" in s else " " * 15
      print(
        f"  {label:32s} {1e3 * s['time_per_solve_s']:7.3f} ms/solve {med} {ratio:6.1f}x  "
        f"gap median {s['gap_median']:.0e} max {s['gap_max']:.0e} (abs "
        f"{s['gap_abs_max']:.0e})  <=1e-4: {100 * s['frac_gap_le_1e-4']:.1f}%"
      )
      rows.append(
        dict(
          family=fam,
          solver=key,
          n=s["n"],
          time_per_solve_ms=1e3 * s["time_per_solve_s"],
          speedup_vs_slsqp_analytic=ratio,
          gap_median=s["gap_median"],
          gap_max=s["gap_max"],
          gap_abs_max=s["gap_abs_max"],
          frac_gap_le_1e4=s["frac_gap_le_1e-4"],
        )
      )
  for name in ("reactive_ip", "mpip", "mpip_fista"):
    s = results["tick"][name]
    print(
      f"[tick] {name:12s} {1e3 * s['time_per_tick_s']:7.3f} ms/tick (p99 "
      f"{1e3 * s['time_p99_s']:.3f} ms) = {s['rate_hz']:8.0f} Hz"
      + (f"  = {s['rate_hz'] / 15.0:.0f}x the paper's ~15 Hz" if name != "reactive_ip" else "")
      + f"; online {1e3 * s['online_time_per_tick_s']:.3f} ms = {s['online_rate_hz']:.0f} Hz"
    )
    rows.append(
      dict(family="tick", solver=name, n=s["ticks"], time_per_solve_ms=1e3 * s["time_per_tick_s"])
    )

  out = result_path(args.out, "bench_mpc.json")
  with open(out, "w") as f:
    json.dump(results, f, indent=1)
  with open(os.path.splitext(out)[0] + ".csv", "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
  print(f"wrote {out} (+ .csv) in {results['wall_s']:.0f} s")
