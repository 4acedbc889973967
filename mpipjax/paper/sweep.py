"""Sweeps over filter and MPC settings, evaluated on held-out strides (offline replay).

Each held-out stride is replayed through the filter from its heel strike: the observed channels
of its first ``observe_fraction`` are fed in (later samples are unobserved), then

* ``phase_error``: |filter phase - true phase| at the last observed sample (true phase
  `t / (T - 1)`),
* ``nrmse_<channel>_<ahead>``: forecast error of each latent channel `ahead` phase later,
  over the channel's sd in the held-out strides,
* ``mpc_relative_cost``: the MPC's optimal predicted cost over the cost of the IP's own (mean)
  control weights (below 1: the planner finds a better command than the reactive IP),
* ``mpc_command_change``: |MPIP command - reactive IP command| (rad).

Settings that keep shapes (noise scale, phase process noise, wrap pull, horizons, cost weights)
are batched in a jitted ``vmap`` over (setting, held-out stride) pairs, in batches planned from
the memory free on each device (or ``sweep.memory_gb``; the plan is printed); shape-changing ones (basis count and width, ensemble size,
control decimation) loop with a progress bar. After each shape group the results are
checkpointed (orbax); a rerun with the same config resumes without redoing finished groups.
Results: one tidy CSV (one row per setting and metric) and a summary plot.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import os
import sys
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from mpipjax import checkpoint, demonstrations, enkf, mpc, parallel
from mpipjax import config as config_lib
from mpipjax.basis import BasisConfig, make_basis
from mpipjax.costs import CONTROL_CHANGE, KNEE_FORCE_REDUCTION, MUSCLE_FORCE_REDUCTION
from mpipjax.data import Demonstrations, select_channels
from mpipjax.eval import store
from mpipjax.primitives import IPModel, fit

AHEAD = (0.1, 0.2, 0.3)
SHAPE_KEYS = config_lib.SWEEP_SHAPE_KEYS
TRACED_KEYS = config_lib.SWEEP_TRACED_KEYS


def shape_groups(cfg: config_lib.Config):
  return list(itertools.product(*(getattr(cfg.sweep, k) for k in SHAPE_KEYS)))


def traced_grid(cfg: config_lib.Config):
  return list(itertools.product(*(getattr(cfg.sweep, k) for k in TRACED_KEYS)))


def metric_names(latent: Sequence[str]) -> tuple[str, ...]:
  return (
    ("phase_error",)
    + tuple(f"nrmse_{c}_{a}" for c in latent for a in AHEAD)
    + ("mpc_relative_cost", "mpc_command_change")
  )


def _load_demos(cfg: config_lib.Config) -> Demonstrations:
  """``[demos]`` restricted to ``ip.channels``."""
  return select_channels(demonstrations.from_config(cfg), cfg.ip.channels)


def _test_arrays(model: IPModel, strides: Sequence[np.ndarray], observe_fraction, every: int):
  """Padded held-out strides, decimated by `every`: observations, masks, and the truth."""
  d = model.layout.n_channels
  observed = np.array([g == "observed" for g in model.layout.groups])
  n_obs = [int(observe_fraction * (len(s) - 1)) for s in strides]
  t_steps = max(n // every + 1 for n in n_obs)
  obs = np.full((len(strides), t_steps, d), np.nan)
  for i, s in enumerate(strides):
    seq = s[: n_obs[i] + 1 : every]
    obs[i, : len(seq)] = seq
  mask = np.isfinite(obs) & observed
  last = np.array([(n // every) * every for n in n_obs])  # sample index of the last observation
  true_phase = last / np.array([len(s) - 1 for s in strides])
  # truth at the look-ahead phases, by linear interpolation in each stride
  truth = np.full((len(strides), len(AHEAD), d), np.nan)
  for i, s in enumerate(strides):
    ph = np.linspace(0, 1, len(s))
    for k, a in enumerate(AHEAD):
      p = true_phase[i] + a
      if p <= 1.0:
        truth[i, k] = [np.interp(p, ph, s[:, j]) for j in range(d)]
  return obs, mask, true_phase, truth


def memory_budget(memory_gb: float, mesh=None) -> tuple[float, str]:
  """`(bytes one batch may take on each device, where that figure comes from)`.

  ``memory_gb`` > 0 is that figure in GB (a CPU host, however many XLA host devices it forms,
  counts as one device: its share is split between them); 0 takes 60% of what is free now: the
  host's ``MemAvailable`` on a CPU, an accelerator's limit less what it holds."""
  devices = list((parallel.batch_mesh() if mesh is None else mesh).devices.flat)
  cpu = devices[0].platform == "cpu"
  share = len(devices) if cpu else 1
  if memory_gb > 0:
    return memory_gb * 1e9 / share, f"sweep.memory_gb = {memory_gb:g}"
  if not cpu:
    stats = devices[0].memory_stats() or {}
    if "bytes_limit" in stats:
      free = stats["bytes_limit"] - stats.get("bytes_in_use", 0)
      return 0.6 * free, f"60% of the {free / 1e9:.1f} GB free on {devices[0].device_kind}"
  try:
    with open("/proc/meminfo") as fh:
      info = dict(line.split(":", 1) for line in fh if ":" in line)
    free = float(info["MemAvailable"].split()[0]) * 1024.0
  except (OSError, KeyError, ValueError):
    free = None
  if free is None:
    return 4e9 / share, "4 GB (free memory unknown here; set sweep.memory_gb)"
  return 0.6 * free / share, f"60% of the host's {free / 1e9:.1f} GB available"


def plan_batches(
  n: int, n_dev: int, budget: float, memory_of, size: int = 0
) -> tuple[int, float | None]:
  """`(batch size, its bytes per device)`: the largest multiple of `n_dev`, at most `n`
  rounded up, whose compiled program (``memory_of(size)``: its bytes per device, or None when
  the backend does not say) fits `budget` bytes per device; `size` > 0: that size (rounded
  up to a multiple of `n_dev`, at most `n`), whatever its memory.

  The whole batch is compiled first (compiling costs about the same at any batch size, and the
  memory analysis allocates nothing): if it fits, that is the plan, one program. Otherwise its
  memory is scaled down in proportion, then, from the two sizes' memories, along the line
  through them (fixed part plus a part per element); the size found is compiled and halved
  until it fits."""
  full = n + (-n) % n_dev
  if size > 0:
    size = min(full, size + (-size) % n_dev)
    return size, memory_of(size)
  used = memory_of(full)
  if used is None or used <= budget:
    return full, used
  size = max(n_dev, int(budget / used * full) // n_dev * n_dev)
  first, used_full = size, used
  used = memory_of(size)
  if used > budget and size > n_dev and used_full > used:  # the line through both sizes
    per = (used_full - used) / (full - size)
    size = max(n_dev, min(size, int((budget - (used - per * size)) / per)) // n_dev * n_dev)
    if size != first:
      used = memory_of(size)
  while used > budget and size > n_dev:
    size = max(n_dev, size // 2 // n_dev * n_dev)
    used = memory_of(size)
  if used > budget:
    raise ValueError(
      f"sweep: one setting on one held-out stride per device needs {used / 1e9:.3g} GB, more "
      f"than the {budget / 1e9:.3g} GB budget; raise sweep.memory_gb or lower ensemble_size "
      "(0: one member per training stride) or n_basis"
    )
  return size, used


def _program_bytes(compiled) -> float | None:
  m = compiled.memory_analysis()
  if m is None:
    return None
  return float(
    m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes - m.alias_size_in_bytes
  )


def run_batched(
  fn, n: int, n_strides: int, shared, budget: tuple[float, str], mesh=None, batch_size: int = 0
):
  """`fn(si, ni, *shared)` for the `n` pairs `(i // n_strides, i % n_strides)`, in batches that
  fit ``budget`` (``memory_budget``; or of `batch_size` pairs), each split over `mesh`'s
  devices; outputs stacked."""
  mesh = parallel.batch_mesh() if mesh is None else mesh
  n_dev = mesh.devices.size
  batched = jax.jit(jax.vmap(fn, in_axes=(0, 0) + (None,) * len(shared)))
  replicated = NamedSharding(mesh, PartitionSpec())
  placed = jax.tree.map(lambda x: jax.device_put(x, replicated), shared)
  programs: dict = {}

  def indices(lo: int, size: int):
    i = np.minimum(np.arange(lo, lo + size), n - 1)  # the last pair repeats: no garbage
    si, ni = np.divmod(i, n_strides)
    return parallel.shard_batch((jnp.asarray(si, jnp.int32), jnp.asarray(ni, jnp.int32)), mesh)

  def program(size: int):
    if size not in programs:
      programs[size] = batched.lower(*indices(0, size), *placed).compile()
    return programs[size]

  size, used = plan_batches(n, n_dev, budget[0], lambda c: _program_bytes(program(c)), batch_size)
  if batch_size:
    budget = (budget[0], budget[1] + f"; batches of sweep.batch_size = {batch_size}")
  n_batches = -(-n // size)
  per = "unknown" if used is None else f"{used / 1e9:.3g} GB"
  print(
    f"  memory plan: {n} (setting, held-out stride) pairs in {n_batches} batch(es) of {size} "
    f"on {n_dev} device(s), {per} per device each, budget {budget[0] / 1e9:.3g} GB per device "
    f"({budget[1]})",
    file=sys.stderr,
    flush=True,
  )
  outs = []
  for lo in range(0, n, size):
    outs.append(jax.tree.map(np.asarray, program(size)(*indices(lo, size), *placed)))
  return jax.tree.map(lambda *xs: np.concatenate(xs)[:n], *outs)


def evaluate_group(cfg: config_lib.Config, demos: Demonstrations, group, traced, mesh=None):
  """All traced settings of one shape group: `(len(traced), n_metrics)` results."""
  n_basis, width_scale, ensemble_size, every = group
  n = len(demos)
  n_test = max(1, int(round(cfg.sweep.holdout * n)))
  train = Demonstrations(demos.schema, demos.trajectories[: n - n_test], demos.sample_rate)
  test = demos.trajectories[n - n_test :]
  kind = cfg.ip.fit.basis.kind
  width = float(make_basis(BasisConfig(kind, int(n_basis))).width) * float(width_scale)
  model = fit(train, dataclasses.replace(cfg.ip.fit, basis=BasisConfig(kind, int(n_basis), width)))
  layout = model.layout
  latent = [c for c, g in zip(layout.names, layout.groups) if g == "latent"]
  lat_idx = np.array([layout.index(c) for c in latent])
  obs, mask, true_phase, truth = _test_arrays(model, test, cfg.sweep.observe_fraction, int(every))
  sd = np.array([np.std(np.concatenate([s[:, j] for s in test])) for j in lat_idx])
  update = cfg.filter.update
  fcfg = enkf.FilterConfig(
    ensemble_size=int(ensemble_size) or None,
    init="prior" if int(ensemble_size) else "demos",
    update=update,
  )
  _, base_params = cfg.filter.build(model)
  mcfg, base_mpc = cfg.mpc.build(model)
  cost_cfg = mcfg.cost
  names = mpc.term_dict(mcfg, jnp.zeros(cost_cfg.n_terms))

  def one(setting, o, m, tp, tr, key):
    noise, q, pull, horizon, wk, wm, wc = setting
    fp = base_params._replace(noise_scale=noise, phase_process_noise=q, wrap_pull=pull)
    s0 = enkf.init(model, fcfg, fp, key)
    state, diag = enkf.filter(model, fp, s0, o, m, key, method=update, dt_steps=float(every))
    k_last = jnp.sum(jnp.any(m, axis=1)) - 1
    phase = diag.phase_mean[k_last]
    phase_err = jnp.abs(jnp.mod(phase - tp + 0.5, 1.0) - 0.5)
    # The state after the (short) unobserved padding tail has only been predicted; forecast
    # from it at offsets shifted back to the last observation.
    cur, _ = enkf.phase_stats(model, state)
    back = jnp.mod(cur - phase + 0.5, 1.0) - 0.5
    mean, _ = enkf.forecast(model, state, jnp.asarray(AHEAD, state.ensemble.dtype) - back)
    err = (mean[:, lat_idx] - tr[:, lat_idx]) / sd
    weights = jnp.zeros(cost_cfg.n_terms, state.ensemble.dtype)
    weights = weights.at[list(names).index(KNEE_FORCE_REDUCTION)].set(wk)
    weights = weights.at[list(names).index(MUSCLE_FORCE_REDUCTION)].set(wm)
    weights = weights.at[list(names).index(CONTROL_CHANGE)].set(wc)
    mp = base_mpc._replace(cost_weights=weights, signal_horizon=horizon, control_horizon=horizon)
    res = mpc.solve(model, state, mcfg, mp, key)
    problem = mpc.prepare(model, state, mcfg, mp)
    # Cost of the reactive IP's control weights (the posterior mean) under the same objective.
    ip_cost = jnp.sum(
      mp.cost_weights / mp.term_scales * mpc.term_values(problem, mcfg, problem.control_mean)
    )
    ip_cmd = mpc.command(model, mcfg, problem.control_mean, problem.phase)
    return (
      phase_err,
      err.T,
      res.cost / jnp.maximum(ip_cost, 1e-12),
      jnp.abs(res.command[0] - ip_cmd[0]),
    )

  # Every (traced setting, held-out stride) pair is one element of the batch, run in batches
  # that fit the memory budget (``plan_batches``), each split over every visible device.
  settings = jnp.asarray(np.array(traced, dtype=np.float64), model.weight_mean.dtype)
  keys = jax.random.split(jax.random.PRNGKey(0), obs.shape[0])
  shared = (
    settings,
    jnp.asarray(obs),
    jnp.asarray(mask),
    jnp.asarray(true_phase),
    jnp.asarray(truth),
    keys,
  )

  def pair(si, ni, settings, o, m, tp, tr, k):
    return one(settings[si], o[ni], m[ni], tp[ni], tr[ni], k[ni])

  n_s, n_n = len(traced), obs.shape[0]
  budget = memory_budget(cfg.sweep.memory_gb, mesh)
  out = run_batched(pair, n_s * n_n, n_n, shared, budget, mesh, cfg.sweep.batch_size)
  pe, err, rel, dcmd = (np.asarray(x).reshape((n_s, n_n) + np.shape(x)[1:]) for x in out)
  err = np.asarray(err)  # (S, N, L, A)
  rows = [np.nanmean(np.asarray(pe), axis=1)]
  for j in range(len(latent)):
    for k in range(len(AHEAD)):
      rows.append(np.sqrt(np.nanmean(err[:, :, j, k] ** 2, axis=1)))
  rows += [np.nanmean(np.asarray(rel), axis=1), np.nanmean(np.asarray(dcmd), axis=1)]
  return np.stack(rows, 1), latent


# Settings that say where a sweep is, not what it computes: the folder it resumes in decides them.
_NOT_IDENTITY = ("name", "out_dir", "threads")


def sweep_identity(config: dict, demos_sha256: str | None) -> dict:
  """What a sweep checkpoint must share with a run to be resumed by it: the resolved config
  without its place (``name``, ``out_dir``, however spelled) and threads, with a demonstrations
  file named by its content (``demos_sha256``) instead of its path."""
  d = {k: v for k, v in config.items() if k not in _NOT_IDENTITY}
  demos = dict(d.get("demos") or {})
  if demos.get("source") == "file":
    demos.pop("path", None)
  d["demos"] = demos
  return {"config": d, "demos_sha256": demos_sha256}


def _same_sweep(metadata: dict, identity: dict) -> bool:
  if "identity" in metadata:
    return metadata["identity"] == identity
  # a checkpoint written before identities were stored: its config, placed anywhere
  return sweep_identity(metadata.get("config") or {}, None)["config"] == identity["config"]


def _check_finite(res: np.ndarray, label: str, names: Sequence[str], traced) -> None:
  bad = ~np.isfinite(res)
  if bad.any():
    ti, mi = np.argwhere(bad)[0]
    setting = ", ".join(f"{k}={v}" for k, v in zip(TRACED_KEYS, traced[ti]))
    raise ValueError(
      f"sweep: {int(bad.sum())} non-finite metric(s) at {label}, e.g. {names[mi]} with "
      f"{setting}; check the swept values (the finished groups are kept)"
    )


def run(cfg: config_lib.Config, progress: bool = True) -> str:
  """Run (or resume) the sweep in ``cfg.run_dir``; returns the path of the tidy CSV."""
  os.makedirs(cfg.run_dir, exist_ok=True)
  config_lib.save_resolved(cfg, os.path.join(cfg.run_dir, "config.json"))
  demos = _load_demos(cfg)
  groups, traced = shape_groups(cfg), traced_grid(cfg)
  latent = [c.name for c in demos.schema.channels if c.group == "latent"]
  names = metric_names(latent)
  ckpt = os.path.join(os.path.abspath(cfg.run_dir), "checkpoint")
  like = {
    "done": np.zeros(len(groups), bool),
    "results": np.full((len(groups), len(traced), len(names)), np.nan),
  }
  saved = checkpoint.restore_state(ckpt, like)
  state = like if saved is None else jax.tree.map(np.asarray, saved.state)
  given = cfg.demos.source == "file"  # a file is named by its content, simulations by settings
  identity = sweep_identity(config_lib.to_dict(cfg), store.demos_digest(demos) if given else None)
  if saved is not None and not _same_sweep(saved.metadata, identity):
    raise ValueError(f"{ckpt}: checkpoint of a different sweep config; use another out_dir")
  t0 = time.perf_counter()
  for gi, group in enumerate(groups):
    label = ", ".join(f"{k}={v}" for k, v in zip(SHAPE_KEYS, group))
    if state["done"][gi]:
      if progress:
        print(f"  [{gi + 1}/{len(groups)}] {label}: done earlier, skipped", file=sys.stderr)
      continue
    res, _ = evaluate_group(cfg, demos, group, traced)
    _check_finite(np.asarray(res), label, names, traced)
    state["results"][gi] = res
    state["done"][gi] = True
    checkpoint.save_state(
      ckpt,
      int(state["done"].sum()),
      state,
      metadata={"config": config_lib.to_dict(cfg), "identity": identity},
    )
    if progress:
      bar = "#" * int(30 * (gi + 1) / len(groups))
      print(
        f"  [{bar:<30s}] {gi + 1}/{len(groups)} {label}: {len(traced)} settings vmapped, "
        f"{time.perf_counter() - t0:.0f} s",
        file=sys.stderr,
        flush=True,
      )
  path = os.path.join(cfg.run_dir, "sweep.csv")
  with open(path, "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["setting"] + list(SHAPE_KEYS) + list(TRACED_KEYS) + ["metric", "value"])
    k = 0
    for gi, group in enumerate(groups):
      for ti, tr in enumerate(traced):
        for mi, m in enumerate(names):
          w.writerow([k] + list(group) + list(tr) + [m, state["results"][gi, ti, mi]])
        k += 1
  try:
    plot(cfg, groups, traced, names, state["results"])
  except ImportError as e:
    print(f"plot skipped: {e}", file=sys.stderr)
  return path


def plot(cfg, groups, traced, names, results):
  """``sweep_summary.png``: each shown metric (rows) against each swept setting (columns),
  averaged over the other settings' values."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  from mpipjax.eval.report import STYLE

  keys = [k for k in SHAPE_KEYS + TRACED_KEYS if len(getattr(cfg.sweep, k)) > 1]
  shown = [m for m in names if m == "phase_error" or m.endswith("_0.2") or m.startswith("mpc_")]
  flat = [(g, t) for g in groups for t in traced]
  res = results.reshape(len(flat), len(names))
  with plt.rc_context(STYLE):
    fig, axes = plt.subplots(
      len(shown),
      max(len(keys), 1),
      figsize=(3.6 * max(len(keys), 1), 2.6 * len(shown) + 0.8),
      squeeze=False,
    )
    for c, key in enumerate(keys):
      vals = [dict(zip(SHAPE_KEYS + TRACED_KEYS, g + t))[key] for g, t in flat]
      uniq = sorted(set(vals))
      for r, m in enumerate(shown):
        j = names.index(m)
        ys = [np.nanmean([res[i, j] for i in range(len(flat)) if vals[i] == u]) for u in uniq]
        axes[r, c].plot([str(u) for u in uniq], ys, "o-")
        axes[r, c].set_xlabel(key)
        axes[r, c].set_ylabel(m)
        axes[r, c].grid(color="0.92")
    fig.suptitle(
      f"Sweep {cfg.name}: {len(flat)} settings; each point the mean over the other settings"
    )
    fig.tight_layout()
    fig.savefig(os.path.join(cfg.run_dir, "sweep_summary.png"), dpi=110)
    plt.close(fig)
