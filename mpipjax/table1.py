"""The paper's simulation experiment (Table 1, Figs. 4-5) on the simulated transtibial amputee.

1. Demonstrations: the reflex walker on the amputee model with the quasi-passive prosthesis plus
   low-frequency random offsets, strides segmented at prosthetic heel strike
   (:func:`mpipjax.sim.demos.simulate`).
2. Fit the IP on the configured channels (observed sensors, latent knee forces and the summed
   prosthetic-side muscle groups, the control).
3. Evaluate passive, reactive IP, MPIP knee-force reduction, MPIP muscle-force reduction and the
   impedance FSM on the same walkers (same perturbed starts) in closed loop
   (:mod:`mpipjax.closed_loop`).
4. Per-stride metrics, mean ± sd, paired differences against passive with 95% CIs, local dynamic
   stability, forecast quality of the latent channels, figures; CSV + Markdown + JSON under
   ``out_dir``.

Knee force: the cost and the main "vertical knee impulse" use the channel named in
``mpc.knee_channel`` (default ``knee_contact_vertical_r``: the bone-on-bone estimate, reaction
plus the muscles crossing the knee, which is the paper's "sum of all external forces ...
including ... muscle forces"); the metrics module's vertical knee impulse integrates the
intersegmental reaction (``knee_reaction_vertical_*``); both are reported.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import closed_loop, controllers, demonstrations, enkf, mpc
from mpipjax import config as config_lib
from mpipjax import data as data_lib
from mpipjax import table1_store as store
from mpipjax.biomech import metrics as metrics_lib
from mpipjax.biomech import stability
from mpipjax.costs import CONTROL_CHANGE, KNEE_FORCE_REDUCTION, MUSCLE_FORCE_REDUCTION
from mpipjax.data import Demonstrations
from mpipjax.primitives import IPModel, fit, reconstruction_report
from mpipjax.table1_store import ControllerResult

PROSTHETIC_MUSCLES = "muscle_groups_r"
DEFAULT_CHANNELS = (
  "heel_force_r",
  "toe_force_r",
  "heel_force_l",
  "toe_force_l",
  "thigh_angle_r",
  "thigh_angle_l",
  "thigh_velocity_r",
  "thigh_velocity_l",
  "prosthesis_ankle_angle",
  "prosthesis_ankle_velocity",
  "knee_contact_vertical_r",
  "knee_contact_vertical_l",
  PROSTHETIC_MUSCLES,
  "prosthesis_offset",
)
CONTROLLERS = ("passive", "quasi_passive", "reactive_ip", "mpip_knee", "mpip_muscle", "impedance")
# Second baselines the MPIP rows are also paired against: the IP's clone of the training
# prosthesis, and the training prosthesis itself (its curve without the random offsets).
SECOND_BASELINES = ("reactive_ip", "quasi_passive")
LDS_CHANNELS = (
  "thigh_angle_r",
  "thigh_angle_l",
  "thigh_velocity_r",
  "thigh_velocity_l",
  "prosthesis_ankle_angle",
  "prosthesis_ankle_velocity",
)


def default_config() -> config_lib.Config:
  """The CPU-sized experiment (``configs/table1_sim.toml`` writes the same settings out)."""
  base = config_lib.Config()
  cost = dataclasses.replace(
    base.mpc.cost,
    weights=config_lib.CostWeights(control_change=0.1),
    knee_channels=("knee_contact_vertical_r",),
    muscle_channels=(PROSTHETIC_MUSCLES,),
    prosthesis_ankle="prosthesis_ankle_angle",
    control=("prosthesis_offset",),
  )
  return dataclasses.replace(
    base,
    name="table1_sim",
    out_dir="experiments/results",
    demos=config_lib.DemosConfig(source="walker", walkers=64, duration=30.0),
    ip=config_lib.IPConfig(
      channels=DEFAULT_CHANNELS,
      fit=config_lib.FitConfig(basis=config_lib.BasisConfig("vonmises", 10)),
    ),
    filter=dataclasses.replace(base.filter, initial_phase_std=0.25, phase_process_noise=1e-9),
    mpc=dataclasses.replace(
      base.mpc,
      n_candidates=8,
      iterations=50,
      signal_horizon=0.3,
      control_horizon=0.3,
      learning_rate=0.1,
      cost=cost,
    ),
    eval=dataclasses.replace(
      base.eval, mode="closed_loop", walkers=8, duration=20.0, prosthesis_every=4, seed=100
    ),
  )


def load_config(path: str | None = None, overrides: Sequence[str] = ()) -> config_lib.Config:
  """`path` (TOML or a resolved JSON) with `overrides`; without a path, :func:`default_config`
  with the overrides."""
  if path is None:
    return config_lib.load_onto(default_config(), overrides)
  return config_lib.load(path, overrides)


def check_config(cfg: config_lib.Config) -> None:
  """What the experiment needs of a config, checked before anything walks.

  Raises:
    ValueError: naming the key.
  """
  if cfg.demos.source == "synthetic":
    raise ValueError("demos.source: Table 1 needs 'walker' demonstrations (or a 'file' of them)")
  if not cfg.mpc.cost.knee_channels or not cfg.mpc.cost.muscle_channels:
    raise ValueError("mpc.cost: Table 1 needs a knee channel and a muscle channel")
  for what, chans in (
    ("mpc.cost.knee_channels", cfg.mpc.cost.knee_channels[:1]),
    ("mpc.cost.muscle_channels", cfg.mpc.cost.muscle_channels[:1]),
  ):
    if cfg.ip.channels and chans[0] not in cfg.ip.channels:
      raise ValueError(f"{what}: {chans[0]!r} is not among ip.channels")
  lc = stability.LyapunovConfig()
  if cfg.eval.lds_strides * lc.samples_per_stride < lc.min_points():
    need = -(-lc.min_points() // lc.samples_per_stride)
    raise ValueError(
      f"eval.lds_strides: the Lyapunov exponent needs >= {need} strides "
      f"({lc.min_points()} samples at {lc.samples_per_stride} per stride), got "
      f"{cfg.eval.lds_strides}"
    )


def knee_channel(cfg: config_lib.Config) -> str:
  """The knee channel of the knee cost and of the main knee impulse column."""
  return cfg.mpc.cost.knee_channels[0]


def derived_values(run: closed_loop.ClosedLoopRun) -> tuple[tuple[str, ...], np.ndarray]:
  """The run's channels plus ``muscle_groups_{r,l}``."""
  return data_lib.with_derived_channels(run.channels, run.values)


def build_controllers(
  model: IPModel,
  cfg: config_lib.Config,
  control_rate: float,
  body_weight: float = 800.0,
  names: Sequence[str] | None = None,
):
  """The controllers `names` (default: ``cfg.eval.controllers``) by name, each for one walker."""
  names = tuple(cfg.eval.controllers if names is None else names)
  bad = [c for c in names if c not in CONTROLLERS]
  if bad:
    raise ValueError(f"names: unknown controllers {bad}; valid: {list(CONTROLLERS)}")
  ctrl_cfg = controllers.ControllerConfig(control=("prosthesis_offset",), control_rate=control_rate)
  fcfg, fparams = cfg.filter.build(model)
  out = {}
  for name in names:
    if name == "passive":
      out[name] = controllers.passive(model.layout, cfg.eval.passive_offset, ctrl_cfg, model)
    elif name == "quasi_passive":
      qp = controllers.QuasiPassiveConfig(
        amplitude=cfg.demos.quasi_passive, load_channels=("heel_force_r", "toe_force_r")
      )
      out[name] = controllers.quasi_passive(model.layout, qp, body_weight, ctrl_cfg, model)
    elif name == "reactive_ip":
      out[name] = controllers.reactive_ip(model, fcfg, fparams, ctrl_cfg)
    elif name == "impedance":
      fsm = controllers.ImpedanceConfig(
        load_channels=("heel_force_r", "toe_force_r"),
        ankle_channel="prosthesis_ankle_angle",
        ankle_velocity_channel="prosthesis_ankle_velocity",
      )
      out[name] = controllers.impedance(
        model.layout, fsm, controllers.default_impedance_params(body_weight), ctrl_cfg, model
      )
    else:
      mcfg, mparams = mpc_setup(model, cfg, name)
      out[name] = controllers.mpip(
        model, mcfg, mparams, fcfg, fparams, dataclasses.replace(ctrl_cfg, control=None)
      )
  return out


def mpc_setup(model: IPModel, cfg: config_lib.Config, name: str):
  """``(MPCConfig, MPCParams)`` of the MPIP row `name`: its own term (knee or muscle force
  reduction) at weight 1 plus ``[mpc.cost.weights]``'s control-change term."""
  term = KNEE_FORCE_REDUCTION if name == "mpip_knee" else MUSCLE_FORCE_REDUCTION
  return cfg.mpc.build(model, {term: 1.0, CONTROL_CHANGE: cfg.mpc.cost.weights.control_change})


# ---- metrics ----------------------------------------------------------------------------------

# One compiled program for every controller's run (dt and body mass are traced, not baked in).
_batched_stride_metrics = jax.jit(jax.vmap(metrics_lib.stride_metrics, in_axes=(0, 0, None, None)))


def run_metrics(run: closed_loop.ClosedLoopRun):
  names, values = derived_values(run)
  signals = jax.vmap(lambda v: metrics_lib.gait_signals(v, names))(jnp.asarray(values))
  strides = jax.tree.map(jnp.asarray, run.strides)
  return _batched_stride_metrics(signals, strides, run.dt, run.body_mass), names, values


def stride_integral(values, names, channel, strides, dt, positive=True):
  col = jnp.asarray(values[..., list(names).index(channel)])
  col = jnp.maximum(col, 0.0) if positive else col
  return np.asarray(
    jax.vmap(lambda x, w: metrics_lib.stride_integral(x, w, dt))(
      col, jax.tree.map(jnp.asarray, strides)
    )
  )


def stride_mean(signal, strides, dt):
  """Per-stride time average of a (n, T) signal."""
  s = jnp.asarray(signal)
  integral = jax.vmap(lambda x, w: metrics_lib.stride_integral(x, w, dt))(
    s, jax.tree.map(jnp.asarray, strides)
  )
  duration = (np.asarray(strides.stop) - np.asarray(strides.start)) * dt
  return np.where(np.asarray(strides.valid), np.asarray(integral) / np.maximum(duration, dt), 0.0)


@functools.partial(jax.jit, static_argnames=("k",))
def _lyapunov_walkers(state, strides, k: int):
  cfg = stability.LyapunovConfig()

  def one(args):
    x, w = args
    r = stability.stride_lyapunov(x, w, cfg, k)
    return jnp.where(r.ok & (jnp.sum(w.valid) >= k), r.exponent, jnp.nan)

  return jax.lax.map(one, (state, strides), batch_size=32)  # each walker: a (k*100)^2 matrix


def lyapunov(values, names, strides, k: int) -> np.ndarray:
  """Per-walker exponent (1/stride) of the ``LDS_CHANNELS`` state over the first `k` counted
  strides; NaN for a walker with fewer (one compiled program for every controller)."""
  n = values.shape[0]
  lc = stability.LyapunovConfig()
  valid = np.asarray(strides.valid)
  if k * lc.samples_per_stride < lc.min_points() or valid.shape[1] < k:
    return np.full(n, np.nan)
  # each walker's first k counted strides only: a (k*100)^2 distance matrix, not (S*100)^2
  first = np.argsort(~valid, axis=1, kind="stable")[:, :k]
  sub = type(strides)(*(jnp.asarray(np.take_along_axis(np.asarray(x), first, 1)) for x in strides))
  idx = [list(names).index(c) for c in LDS_CHANNELS]
  return np.asarray(_lyapunov_walkers(jnp.asarray(values[..., idx]), sub, k), np.float64)


KNEE_CURVE_POINTS = 101


def knee_curve(values, names, strides, channel, body_mass) -> tuple[np.ndarray, int]:
  """Mean and sd ``(2, 101)`` of `channel` (body weights) over the gait cycle of the counted
  strides (the paper's Fig. 5), and how many strides."""
  col = list(names).index(channel)
  grid = np.linspace(0, 100, KNEE_CURVE_POINTS)
  curves = []
  for w in range(values.shape[0]):
    for a, b, ok in zip(*(np.asarray(x[w]) for x in strides)):
      if ok:
        y = values[w, a : b + 1, col]
        curves.append(np.interp(grid, np.linspace(0, 100, len(y)), y))
  if not curves:
    return np.full((2, KNEE_CURVE_POINTS), np.nan), 0
  c = np.stack(curves) / (body_mass * 9.81)
  return np.stack([c.mean(0), c.std(0)]), len(c)


def fig4_observations(
  cfg: config_lib.Config, model: IPModel, run: closed_loop.ClosedLoopRun, names, values
) -> np.ndarray | None:
  """The filter's observations (NaN: not observed) of the first walker with a counted stride,
  up to early stance of that stride: the tick Fig. 4 shows. None without a counted stride."""
  every = cfg.eval.prosthesis_every
  obs_idx = [
    list(names).index(n) if g == "observed" else -1
    for n, g in zip(model.layout.names, model.layout.groups)
  ]
  with_stride = np.nonzero(np.asarray(run.strides.valid).any(1))[0]
  if not len(with_stride):
    return None
  w = int(with_stride[0])
  valid = np.asarray(run.strides.valid[w])
  a = int(np.asarray(run.strides.start[w])[valid][0])
  b = int(np.asarray(run.strides.stop[w])[valid][0])
  seq = values[w, : int(a + 0.15 * (b - a)) : every]
  return np.stack([seq[:, i] if i >= 0 else np.full(len(seq), np.nan) for i in obs_idx], 1)


def controller_result(
  cfg: config_lib.Config, model: IPModel, name: str, run: closed_loop.ClosedLoopRun
) -> ControllerResult:
  """The stride-level numbers of one controller's run (what the table and figures use)."""
  m, names, values = run_metrics(run)
  knee = knee_channel(cfg)
  extra = {
    "knee_cost_impulse": stride_integral(values, names, knee, run.strides, run.dt),
    "knee_contact_impulse_l": stride_integral(
      values, names, "knee_contact_vertical_l", run.strides, run.dt
    ),
    "offset_command": stride_mean(run.commands, run.strides, run.dt),
  }
  curve, count = knee_curve(values, names, run.strides, knee, run.body_mass)
  return ControllerResult(
    name=name,
    metrics=jax.tree.map(np.asarray, m),
    extra=extra,
    fell=np.asarray(run.fell, bool),
    lds=lyapunov(values, names, run.strides, cfg.eval.lds_strides),
    forecast=closed_loop.forecast_nrmse(run, 1.0, names, values) if run.forecasts else None,
    knee_curve=curve,
    knee_strides=count,
    fig4_observations=fig4_observations(cfg, model, run, names, values)
    if name == "mpip_knee"
    else None,
    body_mass=float(run.body_mass),
  )


# ---- the experiment -----------------------------------------------------------------------------


def _progress(msg):
  print(msg, file=sys.stderr, flush=True)


def run(cfg: config_lib.Config, demos: Demonstrations | None = None, resume: bool = False) -> dict:
  """Run the whole experiment; write results under ``cfg.run_dir``; return the summary dict.

  Each controller's stride-level result is written to ``<out_dir>/parts/<controller>.npz`` as
  soon as its walk ends, and the fitted IP to ``parts/ip.npz`` (:mod:`mpipjax.table1_store`).
  With `resume`, the parts already there are reused (their fingerprint must match this run's)
  and only the missing controllers walk: a run cut short resumes, and one table can be built
  over several calls.
  """
  from mpipjax.sim import demos as demos_lib

  check_config(cfg)
  t_start = time.perf_counter()
  os.makedirs(cfg.run_dir, exist_ok=True)
  config_lib.save_resolved(cfg, os.path.join(cfg.run_dir, "config.json"))
  parts = os.path.join(cfg.run_dir, "parts")
  if demos is None and cfg.demos.source == "file":
    demos = demonstrations.from_config(cfg)
  ip_path, ip_fp = os.path.join(parts, "ip.npz"), store.ip_fingerprint(cfg, demos)
  if resume and os.path.exists(ip_path):
    model, correlation = store.load_ip(ip_path, ip_fp)
    _progress(f"[1-2/4] resumed the IP from {ip_path}")
  else:
    if demos is None:
      _progress(f"[1/4] demonstrations: {cfg.demos.walkers} walkers x {cfg.demos.duration:.0f} s")
      demos = demonstrations.from_config(cfg, out=os.path.join(cfg.run_dir, "demos.npz"))
    correlation = demos_lib.offset_load_correlation(demos)
    ipd = data_lib.select_channels(demos, cfg.ip.channels)
    _progress(f"[2/4] fit IP on {len(ipd)} strides, {len(ipd.schema)} channels")
    model = fit(ipd, cfg.ip.fit)
    store.save_ip(ip_path, model, correlation, ip_fp)
  results, todo = {}, []
  for name in cfg.eval.controllers:
    path, fp = os.path.join(parts, f"{name}.npz"), store.result_fingerprint(cfg, model, name)
    if resume and os.path.exists(path):
      results[name] = store.load_result(path, fp)
    else:
      todo.append((name, path, fp))
  if resume:
    _progress(
      f"resume: {len(results)} controllers from {parts} "
      f"({', '.join(results) or 'none'}), {len(todo)} to walk"
    )
  if todo:
    cl_cfg = closed_loop.config_for(cfg)
    walkers = closed_loop.make_walkers(cl_cfg)
    control_rate = 1.0 / (walkers.control_dt * cfg.eval.prosthesis_every)
    ctrls = build_controllers(
      model, cfg, control_rate, walkers.tm.sensors.total_weight, names=[name for name, _, _ in todo]
    )
    latent = [c for c, g in zip(model.layout.names, model.layout.groups) if g == "latent"]
    _progress(
      f"[3/4] closed loop: {len(todo)} controllers x {cfg.eval.walkers} walkers x "
      f"{cfg.eval.duration:.0f} s, prosthesis at {control_rate:.0f} Hz"
    )
    for name, path, fp in todo:
      r = closed_loop.run(name, ctrls[name], walkers, cl_cfg, model=model, latent=latent)
      results[name] = controller_result(cfg, model, name, r)
      store.save_result(path, results[name], fp)
      del r  # the full recording is large; the part keeps what the table needs
  results = {name: results[name] for name in cfg.eval.controllers}
  _progress("[4/4] metrics, table, figures")
  summary = tabulate(cfg, results, correlation)
  summary["fit_rmse"] = reconstruction_report(model)
  summary["wall_s"] = time.perf_counter() - t_start
  with open(os.path.join(cfg.run_dir, "summary.json"), "w") as f:
    json.dump(summary, f, indent=1, default=float)
  try:
    figures(cfg, model, results)
  except ImportError as e:  # matplotlib is a dependency; say so if an install lacks it
    _progress(f"figures skipped: {e}")
  _progress(f"done in {summary['wall_s']:.0f} s; results in {cfg.run_dir}")
  return summary


COLUMNS = (
  ("medial_knee_impulse_r", "Medial knee impulse (N·m·s)"),
  ("knee_cost_impulse", "Vertical knee impulse, cost knee {knee} (N·s)"),
  ("vertical_knee_impulse_r", "Vertical knee reaction impulse r (N·s)"),
  ("vertical_knee_impulse_l", "Vertical knee reaction impulse l (N·s)"),
  ("knee_contact_impulse_l", "Vertical knee contact impulse l (N·s)"),
  ("muscle_impulse_r", "Muscle impulse r, six groups (N·s)"),
  ("prosthetic_torque_impulse", "Prosthetic impulse (N·m·s)"),
  ("prosthetic_grf_impulse", "Prosthetic foot GRF impulse (N·s)"),
  ("offset_command", "Offset command, stride mean (rad)"),
  ("walking_speed", "Speed (m/s)"),
  ("step_length_symmetry", "Step-length SI"),
  ("stance_time_symmetry", "Stance-time SI"),
)


def tabulate(cfg: config_lib.Config, results: dict, correlation) -> dict:
  """Table 1 from the controllers' :class:`ControllerResult` (``"passive"`` among them)."""
  base = "passive"
  rows, table = [], {}
  n = cfg.eval.walkers
  metrics = {name: res.metrics for name, res in results.items()}
  extra = {name: res.extra for name, res in results.items()}
  for name, res in results.items():
    m = metrics[name]
    row = {
      "controller": name,
      "strides": int(np.asarray(m.valid).sum()),
      "falls": int(np.asarray(res.fell).sum()),
      "walkers": n,
      "falls_per_1000_strides": float(
        1000 * np.asarray(res.fell).sum() / max(int(np.asarray(m.valid).sum()), 1)
      ),
    }
    for key, _ in COLUMNS:
      if key in extra[name]:
        vals, valid = extra[name][key], np.asarray(m.valid)
        bvals, bvalid = extra[base][key], np.asarray(metrics[base].valid)
      else:
        v = getattr(m, key)
        vals = None if v is None else np.asarray(v)
        mask = "steps_found" if key.startswith("step_length") else "valid"
        valid = np.asarray(getattr(m, mask))
        bv = getattr(metrics[base], key)
        bvals = None if bv is None else np.asarray(bv)
        bvalid = np.asarray(getattr(metrics[base], mask))
      note = metrics_lib.PLANAR_MEDIAL_REASON if key.startswith("medial") else ""
      s = metrics_lib.summarize(vals, valid, bvals if name != base else None, bvalid, note=note)
      row[key] = s
    finite = np.isfinite(res.lds)
    row["lds"] = (
      metrics_lib.summarize(res.lds, finite)
      if finite.any()
      else metrics_lib.summarize(
        None, note=f"no walker has {cfg.eval.lds_strides} counted strides (eval.lds_strides)"
      )
    )
    row["forecast_nrmse"] = res.forecast
    rows.append(row)
    table[name] = row

  # The MPIP rows against the second baselines as well (paired, on the cost's own measure).
  def measure(name, key):
    return extra[name][key] if key in extra[name] else np.asarray(getattr(metrics[name], key))

  vs: dict[str, dict[str, metrics_lib.Summary]] = {}
  for second in SECOND_BASELINES:
    vs[second] = {}
    for name in ("mpip_knee", "mpip_muscle"):
      if name in results and second in results:
        key = "knee_cost_impulse" if name == "mpip_knee" else "muscle_impulse_r"
        vs[second][name] = metrics_lib.summarize(
          measure(name, key),
          np.asarray(metrics[name].valid),
          measure(second, key),
          np.asarray(metrics[second].valid),
        )
  write_tables(cfg, rows, vs, correlation)
  return {
    "rows": [_plain(row) for row in rows],
    **{f"vs_{second}": _plain(vs[second]) for second in SECOND_BASELINES},
    "offset_load_correlation": correlation,
    "lds_strides": cfg.eval.lds_strides,
  }


def _plain(obj):
  """NamedTuples (Summary, PairedDifference) to dicts, recursively (for JSON)."""
  if hasattr(obj, "_asdict"):
    return {k: _plain(v) for k, v in obj._asdict().items()}
  if isinstance(obj, dict):
    return {k: _plain(v) for k, v in obj.items()}
  return obj


def _cell(s, digits=3):
  return metrics_lib.format_cell(s, digits) if s is not None else ""


SECOND_BASELINE_TITLES = {
  "reactive_ip": "Paired against reactive IP (the IP's clone of the training prosthesis):",
  "quasi_passive": "Paired against quasi-passive (the training prosthesis's curve without its "
  "random offsets, which the paper calls the passive prosthesis):",
}


def write_tables(cfg, rows, vs, correlation):
  knee = knee_channel(cfg)
  heads = [h.format(knee=knee) for _, h in COLUMNS]
  md = [
    f"# {cfg.name}: closed-loop simulation (Table 1)",
    "",
    f"Planar MyoLeg26 transtibial amputee (prosthesis right), reflex walker "
    f"`{cfg.walker.params}`; {cfg.eval.walkers} walkers x {cfg.eval.duration:.0f} s per controller, "
    "same starts; mean ± sd over strides (n); Δ vs passive: paired mean [95% CI] (%).",
    "",
    "| Controller | strides | falls | " + " | ".join(heads) + " | LDS λ (1/stride) |",
    "|" + "---|" * (len(heads) + 4),
  ]
  csv = ["controller,metric,mean,sd,n,diff_mean,diff_ci_low,diff_ci_high,diff_percent"]
  for row in rows:
    cells = []
    for key, _ in COLUMNS:
      s = row[key]
      c = _cell(s)
      if s.difference is not None and s.available:
        d = s.difference
        pct = f" ({d.percent:+.1f}%)" if math.isfinite(d.percent) else ""  # baseline mean 0
        c += f"<br>Δ {d.mean:.3g} [{d.ci_low:.3g}, {d.ci_high:.3g}]{pct}"
      cells.append(c)
      d = s.difference
      csv.append(
        ",".join(
          str(x)
          for x in [
            row["controller"],
            key,
            s.mean,
            s.sd,
            s.n,
            d.mean if d else "",
            d.ci_low if d else "",
            d.ci_high if d else "",
            d.percent if d else "",
          ]
        )
      )
    csv.append(f"{row['controller']},lds,{row['lds'].mean},{row['lds'].sd},{row['lds'].n},,,,")
    csv.append(f"{row['controller']},falls,{row['falls']},,{row['walkers']},,,,")
    md.append(
      f"| {row['controller']} | {row['strides']} | {row['falls']}/{row['walkers']} | "
      + " | ".join(cells)
      + f" | {_cell(row['lds'])} |"
    )
  for second, pairs in vs.items():
    if not pairs:
      continue
    md += ["", SECOND_BASELINE_TITLES[second], ""]
    for name, s in pairs.items():
      d = s.difference
      md.append(
        f"- {name}: Δ {d.mean:.4g} [{d.ci_low:.4g}, {d.ci_high:.4g}] ({d.percent:+.1f}%), "
        f"n = {d.n} pairs"
      )
  md += [
    "",
    "Paper (OpenSim, 60 strides): MPIP knee -18% vertical and -34% medial knee impulse; "
    "MPIP muscle -11% muscle impulse, against passive.",
    "",
    "Forecast quality of the latent channels in closed loop (NRMSE = RMSE / sd, at 0.1 / "
    "0.2 / 0.3 phase ahead):",
    "",
  ]
  for row in rows:
    if row.get("forecast_nrmse"):
      parts = [
        f"{ch}: " + " / ".join("n/a" if v is None else f"{v:.2f}" for v in d.values())
        for ch, d in row["forecast_nrmse"].items()
      ]
      md.append(f"- {row['controller']}: " + "; ".join(parts))
  md += [
    "",
    "Training data: offset vs load correlation across strides: "
    + ", ".join(
      f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}" for k, v in correlation.items()
    ),
  ]
  with open(os.path.join(cfg.run_dir, "table1.md"), "w") as f:
    f.write("\n".join(md) + "\n")
  with open(os.path.join(cfg.run_dir, "table1.csv"), "w") as f:
    f.write("\n".join(csv) + "\n")
  print("\n".join(md))


def figures(cfg: config_lib.Config, model: IPModel, results: dict) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  knee = knee_channel(cfg)
  fig, ax = plt.subplots(figsize=(6, 4))
  grid = np.linspace(0, 100, KNEE_CURVE_POINTS)
  for name, res in results.items():
    if res.knee_strides:
      mean, sd = res.knee_curve
      ax.plot(grid, mean, label=f"{name} (n={res.knee_strides})")
      ax.fill_between(grid, mean - sd, mean + sd, alpha=0.15)
  ax.set_xlabel("gait cycle (%) from prosthetic heel strike")
  ax.set_ylabel(f"{knee} (body weights)")
  ax.legend(fontsize=7)
  ax.set_title("Knee force over the gait cycle (cf. paper Fig. 5)")
  fig.tight_layout()
  fig.savefig(os.path.join(cfg.run_dir, "fig5_knee_force.png"), dpi=120)
  plt.close(fig)
  if "mpip_knee" in results:
    if results["mpip_knee"].fig4_observations is None:
      _progress("fig4 skipped: no walker has a counted stride")
    else:
      figure_candidates(cfg, model, results["mpip_knee"].fig4_observations)


def figure_candidates(cfg, model, obs):
  """Fig. 4: the MPC's candidates at one tick (the filter replayed on `obs`, the sensors of
  the first walker with a counted stride up to its early stance)."""
  import matplotlib.pyplot as plt

  every = cfg.eval.prosthesis_every
  mcfg, mparams = mpc_setup(model, cfg, "mpip_knee")
  fcfg, fparams = cfg.filter.build(model)
  s0 = enkf.init(model, fcfg, fparams, jax.random.PRNGKey(0))
  state, _ = enkf.filter(
    model,
    fparams,
    s0,
    jnp.asarray(obs, jnp.float32),
    None,
    jax.random.PRNGKey(1),
    method=cfg.filter.update,
    dt_steps=float(every),
  )
  res = mpc.solve(model, state, mcfg, mparams, jax.random.PRNGKey(2))
  problem = mpc.prepare(model, state, mcfg, mparams)
  k = model.layout.index(knee_channel(cfg))
  grid = np.asarray(res.grid_phases)
  traj = jax.vmap(lambda v: mpc.trajectories(model, problem, v, res.grid_phases))(
    res.candidate_weights
  )
  fig, ax = plt.subplots(figsize=(6, 4))
  x = np.arange(len(grid)) / (len(grid) - 1) * float(mparams.signal_horizon)
  for i in range(traj.shape[0]):
    ax.plot(x, np.asarray(traj[i, :, k]), color="0.7", lw=0.8)
  ax.plot(x, np.asarray(res.trajectories[:, k]), color="C3", lw=2, label="chosen (min cost)")
  ip_traj = mpc.trajectories(model, problem, problem.control_mean, res.grid_phases)
  ax.plot(x, np.asarray(ip_traj[:, k]), "k--", label="IP mean control")
  ax.set_xlabel(f"phase ahead of {float(res.phase):.2f}")
  ax.set_ylabel(f"predicted {knee_channel(cfg)} (N)")
  ax.set_title("MPC candidates (grey) and the chosen one (cf. paper Fig. 4)")
  ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(os.path.join(cfg.run_dir, "fig4_mpc_candidates.png"), dpi=120)
  plt.close(fig)
