"""Table 1 from the controllers' stride-level results: Markdown, CSV and the summary dict, with
paired differences against passive (and the MPIP rows against the second baselines); Figs. 4-5.
"""

from __future__ import annotations

import math
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import config as config_lib
from mpipjax import enkf, mpc
from mpipjax.biomech import metrics as metrics_lib
from mpipjax.eval.results import KNEE_CURVE_POINTS, knee_channel
from mpipjax.primitives import IPModel

# Second baselines the MPIP rows are also paired against: the IP's clone of the training
# prosthesis, and the training prosthesis itself (its curve without the random offsets).
SECOND_BASELINES = ("reactive_ip", "quasi_passive")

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


def figures(cfg: config_lib.Config, model: IPModel, results: dict, knee_mpc=None) -> None:
  """Fig. 5 (the knee force over the gait cycle, every controller) and, with `knee_mpc` (the
  MPIP knee row's ``(MPCConfig, MPCParams)``), Fig. 4 (its MPC's candidates at one tick)."""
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
  if "mpip_knee" in results and knee_mpc is not None:
    if results["mpip_knee"].fig4_observations is None:
      print("fig4 skipped: no walker has a counted stride", file=sys.stderr, flush=True)
    else:
      figure_candidates(cfg, model, results["mpip_knee"].fig4_observations, *knee_mpc)


def figure_candidates(cfg, model, obs, mcfg, mparams):
  """Fig. 4: the MPC's candidates at one tick (the filter replayed on `obs`, the sensors of
  the first walker with a counted stride up to its early stance)."""
  import matplotlib.pyplot as plt

  every = cfg.eval.prosthesis_every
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
