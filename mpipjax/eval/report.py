"""Table 1 from the controllers' stride-level results: Markdown, CSV and the summary dict; Figs. 4-5.

Statistics. A cell shows the unpaired mean ± sd over a controller's counted strides. Its Δ is
**walker-level**: each walker's mean over its counted strides under the controller and under the
baseline, the paired difference across the walkers with a counted stride under both (the others
are dropped; the cell says how many walkers it uses), and the t-interval with walkers - 1 degrees
of freedom (:func:`mpipjax.biomech.stats.walker_paired_ci`). Strides of one walker are
correlated, so the stride-level interval (strides paired by walker and stride index,
:func:`mpipjax.biomech.metrics.summarize`) is too narrow; it stays in the CSV and the summary
dict, named so. For the impulse columns the same is done per second as well: a walker's value is
its summed impulse over its summed stride time, since some controllers change the stride time.
Every row is paired against ``passive`` and, when present, ``quasi_passive`` (the paper's
passive prosthesis); the MPIP rows also against :data:`SECOND_BASELINES` on their cost's measure.
A walker that fell counts with its strides before the fall. :data:`CAPTURED` gives the fraction
of a best fixed curve's reduction against quasi-passive that an MPIP row captures
(:func:`mpipjax.biomech.stats.ratio_ci`, Fieller's interval).
"""

from __future__ import annotations

import csv as csv_lib
import math
import os
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import config as config_lib
from mpipjax import enkf, mpc
from mpipjax.biomech import metrics as metrics_lib
from mpipjax.biomech import stats as stats_lib
from mpipjax.eval.results import KNEE_CURVE_POINTS, knee_channel
from mpipjax.primitives import IPModel

BASELINES = ("passive", "quasi_passive")  # every row is paired against these (when present)
# Second baselines the MPIP rows are also paired against: the IP's clone of the training
# prosthesis, and the training prosthesis itself (its curve without the random offsets).
SECOND_BASELINES = ("reactive_ip", "quasi_passive")
# The measure each MPIP row's cost reduces (its pairing against the second baselines).
COST_MEASURES = {
  "mpip_knee": "knee_cost_impulse",
  "mpip_muscle": "muscle_impulse_r",
  "mpip_intact_knee": "knee_contact_impulse_l",
  "mpip_medial_knee": "medial_knee_impulse_r",
}
# (controller, yardstick, measure): the fraction of the yardstick's (the best fixed curve's)
# reduction of the measure against quasi-passive that the controller captures.
CAPTURED = (
  ("mpip_knee", "best_fixed_knee", "knee_cost_impulse"),
  ("mpip_muscle", "best_fixed_muscle", "muscle_impulse_r"),
  ("mpip_intact_knee", "best_fixed_intact_knee", "knee_contact_impulse_l"),
  ("mpip_medial_knee", "best_fixed_medial_knee", "medial_knee_impulse_r"),
)
CAPTURED_BASELINE = "quasi_passive"

COLUMNS = (
  ("medial_knee_impulse_r", "Medial knee impulse (N·m·s)"),
  ("medial_knee_impulse_l", "Medial knee impulse l (N·m·s)"),
  ("knee_cost_impulse", "Vertical knee impulse, cost knee {knee} (N·s)"),
  ("vertical_knee_impulse_r", "Vertical knee reaction impulse r (N·s)"),
  ("vertical_knee_impulse_l", "Vertical knee reaction impulse l (N·s)"),
  ("knee_contact_impulse_l", "Vertical knee contact impulse l (N·s)"),
  ("muscle_impulse_r", "Muscle impulse r, six groups (N·s)"),
  ("prosthetic_torque_impulse", "Prosthetic impulse (N·m·s)"),
  ("prosthetic_grf_impulse", "Prosthetic foot GRF impulse (N·s)"),
  ("offset_command", "Offset command, stride mean (rad)"),
  ("ankle_asymmetry", "Ankle-angle asymmetry, RMS (deg)"),
  ("walking_speed", "Speed (m/s)"),
  ("step_length_symmetry", "Step-length SI"),
  ("stance_time_symmetry", "Stance-time SI"),
)
# Columns a planar table leaves out (it keeps the medial knee impulse's n/a column, with its reason).
THREE_D_ONLY = ("medial_knee_impulse_l",)
# The columns integrated over a stride: also compared per second (impulse / stride time).
IMPULSE_COLUMNS = (
  "medial_knee_impulse_r",
  "medial_knee_impulse_l",
  "knee_cost_impulse",
  "vertical_knee_impulse_r",
  "vertical_knee_impulse_l",
  "knee_contact_impulse_l",
  "muscle_impulse_r",
  "prosthetic_torque_impulse",
  "prosthetic_grf_impulse",
)


def _column(res, key):
  """``(values, valid)`` of one column of a :class:`ControllerResult` (values ``None``: n/a)."""
  m = res.metrics
  if key in res.extra:
    return np.asarray(res.extra[key]), np.asarray(m.valid)
  v = getattr(m, key)
  mask = "steps_found" if key.startswith("step_length") else "valid"
  return (None if v is None else np.asarray(v)), np.asarray(getattr(m, mask))


def walker_values(res, key: str, per_second: bool = False) -> np.ndarray | None:
  """``(walkers,)`` each walker's mean of a column over its counted strides (NaN: none), or with
  ``per_second`` its summed value over its summed stride time; ``None`` for an n/a column."""
  vals, valid = _column(res, key)
  if vals is None:
    return None
  time = np.asarray(res.metrics.stride_time) if per_second else None
  return stats_lib.walker_values(vals, valid, time)


def walker_difference(res, base, key: str) -> dict | None:
  """Walker-level paired difference of one column, ``res - base``: ``{"per_stride":
  WalkerCI, "per_second": WalkerCI or None}`` (per second for :data:`IMPULSE_COLUMNS` only);
  ``None`` for an n/a column."""
  x, b = walker_values(res, key), walker_values(base, key)
  if x is None or b is None:
    return None
  per_second = None
  if key in IMPULSE_COLUMNS:
    per_second = stats_lib.walker_paired_ci(
      walker_values(res, key, True), walker_values(base, key, True)
    )
  return {"per_stride": stats_lib.walker_paired_ci(x, b), "per_second": per_second}


def captured(res, yardstick, base, key: str) -> dict:
  """The fraction of the yardstick's reduction (against ``base``) of a column that ``res``
  captures: per walker ``a = res - base`` and ``b = yardstick - base`` over the walkers with a
  counted stride under all three, ``mean(a) / mean(b)`` with Fieller's 95% interval, per stride
  and per second: ``{"per_stride": RatioCI, "per_second": RatioCI}`` (ratios; x100 for %)."""
  out = {}
  for label, per_second in (("per_stride", False), ("per_second", True)):
    x, y, b = (walker_values(r, key, per_second) for r in (res, yardstick, base))
    if x is None or y is None or b is None:
      raise ValueError(f"captured: {key!r} is not available")
    keep = ~np.isnan(x) & ~np.isnan(y) & ~np.isnan(b)
    out[label] = stats_lib.ratio_ci(x[keep] - b[keep], y[keep] - b[keep])
  return out


def tabulate(cfg: config_lib.Config, results: dict, correlation, echo: bool = True) -> dict:
  """Table 1 from the controllers' :class:`ControllerResult` (``"passive"`` among them).

  Returns:
    the summary dict: ``rows`` (per controller: counts, falls, and per column a
    :class:`metrics.Summary`, mean ± sd over strides with the *stride-level* paired difference
    against passive; ``paired``: baseline -> column -> :func:`walker_difference`, walker-level);
    ``vs_<second>`` (stride-level) and ``walker_vs_<second>`` (walker-level, with the measure)
    for the MPIP rows against :data:`SECOND_BASELINES`; ``captured``: one entry per
    :data:`CAPTURED` triple whose rows are all present (:func:`captured`).
  """
  base = "passive"
  rows, table = [], {}
  n = cfg.eval.walkers
  metrics = {name: res.metrics for name, res in results.items()}
  baselines = [b for b in BASELINES if b in results]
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
      vals, valid = _column(res, key)
      bvals, bvalid = _column(results[base], key)
      note = metrics_lib.PLANAR_MEDIAL_REASON if key.startswith("medial") and vals is None else ""
      s = metrics_lib.summarize(vals, valid, bvals if name != base else None, bvalid, note=note)
      row[key] = s
    row["paired"] = {
      b: {key: walker_difference(res, results[b], key) for key, _ in COLUMNS}
      for b in baselines
      if b != name
    }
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
  vs: dict[str, dict[str, metrics_lib.Summary]] = {}
  walker_vs: dict[str, dict[str, dict]] = {}
  for second in SECOND_BASELINES:
    vs[second], walker_vs[second] = {}, {}
    for name, key in COST_MEASURES.items():
      if name in results and second in results:
        vals, valid = _column(results[name], key)
        bvals, bvalid = _column(results[second], key)
        vs[second][name] = metrics_lib.summarize(vals, valid, bvals, bvalid)
        pair = walker_difference(results[name], results[second], key)
        if pair is not None:
          walker_vs[second][name] = {"measure": key, **pair}
  caught = [
    {
      "controller": name,
      "yardstick": yard,
      "measure": key,
      "baseline": CAPTURED_BASELINE,
      # a row that makes more walkers fall than the training prosthesis's curve is not
      # admissible: its survivors' impulses alone are biased (the yardstick obeys the same rule)
      "admissible": bool(
        np.asarray(results[name].fell).sum() <= np.asarray(results[CAPTURED_BASELINE].fell).sum()
      ),
      "yardstick_admissible": bool(
        np.asarray(results[yard].fell).sum() <= np.asarray(results[CAPTURED_BASELINE].fell).sum()
      ),
      **captured(results[name], results[yard], results[CAPTURED_BASELINE], key),
    }
    for name, yard, key in CAPTURED
    if name in results and yard in results and CAPTURED_BASELINE in results
  ]
  write_tables(cfg, rows, walker_vs, correlation, caught, echo)
  return {
    "rows": [_plain(row) for row in rows],
    **{f"vs_{second}": _plain(vs[second]) for second in SECOND_BASELINES},
    **{f"walker_vs_{second}": _plain(walker_vs[second]) for second in SECOND_BASELINES},
    "captured": _plain(caught),
    "offset_load_correlation": correlation,
    "lds_strides": cfg.eval.lds_strides,
  }


def _plain(obj):
  """NamedTuples (Summary, PairedDifference, WalkerCI, RatioCI) to dicts, recursively (JSON)."""
  if hasattr(obj, "_asdict"):
    return {k: _plain(v) for k, v in obj._asdict().items()}
  if isinstance(obj, dict):
    return {k: _plain(v) for k, v in obj.items()}
  if isinstance(obj, list):
    return [_plain(v) for v in obj]
  return obj


def _cell(s, digits=3):
  return metrics_lib.format_cell(s, digits) if s is not None else ""


def _delta(d, label="Δ"):
  """``"Δ mean [lo, hi] (pct%, n w)"`` of a :class:`WalkerCI`."""
  pct = f"{d.percent:+.1f}%, " if math.isfinite(d.percent) else ""  # baseline mean 0
  return f"{label} {d.mean:.3g} [{d.ci_low:.3g}, {d.ci_high:.3g}] ({pct}{d.n} w)"


def _delta_cell(pair):
  """The Δ lines of a cell from a :func:`walker_difference` (``""`` for none)."""
  if pair is None:
    return ""
  c = _delta(pair["per_stride"])
  if pair["per_second"] is not None:
    c += "<br>" + _delta(pair["per_second"], "Δ/s")
  return c


def _ratio(r):
  """``"X% [lo, hi]"`` of a :class:`RatioCI`, or the reason its set is not an interval."""
  est = f"{100 * r.estimate:.1f}%" if math.isfinite(r.estimate) else "n/a"
  if r.bounded:
    return f"{est} [{100 * r.ci_low:.1f}, {100 * r.ci_high:.1f}]%"
  return f"{est} (no bounded 95% CI: {r.reason})"


SECOND_BASELINE_TITLES = {
  "reactive_ip": "Paired against reactive IP (the IP's clone of the training prosthesis):",
  "quasi_passive": "Paired against quasi-passive (the training prosthesis's curve without its "
  "random offsets, which the paper calls the passive prosthesis):",
}

WALKER_STATS = (
  "Δ: paired over walkers, 95% CI, n walkers (w): each walker's mean over its counted strides, "
  "controller - {base}, then the t-interval across the walkers with a counted stride under "
  "both (walkers - 1 degrees of freedom; a walker that fell counts with its strides before the "
  "fall), with % of the {base} walker mean; Δ/s: the same per second (a walker's summed impulse "
  "over its summed stride time)."
)


def _csv_header():
  head = ["controller", "metric", "mean", "sd", "n"]
  for b in BASELINES:
    for per in ("walker", "walker_per_s"):
      head += [f"{b}_{per}_{f}" for f in ("diff", "ci_low", "ci_high", "percent", "walkers")]
  head += [
    f"passive_stride_{f}" for f in ("diff_mean", "diff_ci_low", "diff_ci_high", "percent", "pairs")
  ]
  head += ["captured_yardstick"]
  for per in ("", "per_s_"):
    head += [f"captured_{per}{f}" for f in ("percent", "ci_low", "ci_high", "walkers", "note")]
  return head


def _walker_csv(d):
  if d is None:
    return [""] * 5
  return [d.mean, d.ci_low, d.ci_high, d.percent, d.n]


def _captured_csv(c):
  if c is None:
    return [""] * 11
  out = [c["yardstick"]]
  for per in ("per_stride", "per_second"):
    r = c[per]
    out += [100 * r.estimate, 100 * r.ci_low, 100 * r.ci_high, r.n, r.reason]
  return out


def write_tables(cfg, rows, walker_vs, correlation, caught=(), echo: bool = True):
  """``table1.md`` and ``table1.csv`` under ``cfg.run_dir`` (and the Markdown to stdout)."""
  knee = knee_channel(cfg)
  three_d = any(row["medial_knee_impulse_r"].available for row in rows)
  # the planar tables keep their one (n/a) medial column; a 3D world's shows both knees
  columns = [c for c in COLUMNS if three_d or c[0] not in THREE_D_ONLY]
  heads = [h.format(knee=knee) for _, h in columns]
  if three_d:  # both knees' medial impulses: name the first one's side too
    heads[0] = heads[0].replace("Medial knee impulse (", "Medial knee impulse r (")
  table_head = [
    "| Controller | strides | falls | " + " | ".join(heads) + " | LDS λ (1/stride) |",
    "|" + "---|" * (len(heads) + 4),
  ]
  md = [
    f"# {cfg.name}: closed-loop simulation (Table 1)",
    "",
    f"{'3D' if three_d else 'Planar'} MyoLeg26 transtibial amputee (prosthesis right), reflex walker "
    f"`{cfg.walker.params}`; {cfg.eval.walkers} walkers x {cfg.eval.duration:.0f} s per controller, "
    "same starts; mean ± sd over strides (n); " + WALKER_STATS.format(base="passive"),
    "",
    *table_head,
  ]
  caught_by = {(c["controller"], c["measure"]): c for c in caught}
  csv = [_csv_header()]
  for row in rows:
    cells = []
    for key, _ in columns:
      s = row[key]
      c = _cell(s)
      pair = row["paired"].get("passive", {}).get(key)
      if pair is not None and s.available:
        c += "<br>" + _delta_cell(pair)
      cells.append(c)
      d = s.difference
      line = [row["controller"], key, s.mean, s.sd, s.n]
      for b in BASELINES:
        pair = row["paired"].get(b, {}).get(key)
        line += _walker_csv(pair and pair["per_stride"])
        line += _walker_csv(pair and pair["per_second"])
      line += [d.mean, d.ci_low, d.ci_high, d.percent, d.n] if d else [""] * 5
      line += _captured_csv(caught_by.get((row["controller"], key)))
      csv.append(line)
    blank = [""] * (len(csv[0]) - 5)
    csv.append([row["controller"], "lds", row["lds"].mean, row["lds"].sd, row["lds"].n, *blank])
    csv.append([row["controller"], "falls", row["falls"], "", row["walkers"], *blank])
    md.append(
      f"| {row['controller']} | {row['strides']} | {row['falls']}/{row['walkers']} | "
      + " | ".join(cells)
      + f" | {_cell(row['lds'])} |"
    )
  if any("quasi_passive" in row["paired"] for row in rows):
    md += [
      "",
      SECOND_BASELINE_TITLES["quasi_passive"],
      WALKER_STATS.format(base="quasi-passive"),
      "",
    ]
    md += table_head
    for row in rows:
      if "quasi_passive" not in row["paired"]:
        continue
      cells = [
        _delta_cell(row["paired"]["quasi_passive"][key]) if row[key].available else "n/a"
        for key, _ in columns
      ]
      md.append(
        f"| {row['controller']} | {row['strides']} | {row['falls']}/{row['walkers']} | "
        + " | ".join(cells)
        + " | |"
      )
  for second, pairs in walker_vs.items():
    if not pairs:
      continue
    title = SECOND_BASELINE_TITLES[second].rstrip(":")
    md += ["", f"{title}, each MPIP row on its cost's measure, paired over walkers:", ""]
    for name, p in pairs.items():
      md.append(f"- {name}, {p['measure']}: " + _delta_cell(p).replace("<br>", "; "))
  if caught:
    md += [
      "",
      "Fraction of the achievable reduction captured: per walker, a = controller - "
      "quasi-passive and b = best fixed curve - quasi-passive over the walkers with counted "
      "strides under all three; mean(a) / mean(b) with Fieller's 95% CI:",
      "",
    ]
    for c in caught:
      r = c["per_stride"]
      md.append(
        f"- {c['controller']}, {c['measure']}: captured: {_ratio(r)} of the best fixed "
        f"curve's ({c['yardstick']}) reduction against quasi-passive per stride; "
        f"{_ratio(c['per_second'])} per second; {r.n} walkers"
        + (
          "" if c["admissible"] else "; NOT ADMISSIBLE: more walkers fell than under quasi-passive"
        )
        + (
          ""
          if c["yardstick_admissible"]
          else "; the best fixed curve made more evaluation walkers fall than quasi-passive"
        )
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
  with open(os.path.join(cfg.run_dir, "table1.csv"), "w", newline="") as f:
    csv_lib.writer(f, lineterminator="\n").writerows(csv)
  if echo:
    print("\n".join(md))


# The forest plot's panels: (column, title) on the measures the MPIP costs reduce.
FOREST_PANELS = (
  ("knee_cost_impulse", "prosthetic knee contact impulse"),
  ("knee_contact_impulse_l", "intact knee contact impulse"),
  ("muscle_impulse_r", "prosthetic-side muscle impulse (six groups)"),
)
# A 3D walker's panel beside them (the planar figure and headline keep the three).
MEDIAL_PANEL = ("medial_knee_impulse_r", "prosthetic medial knee impulse")
FOREST_BASELINE = "quasi_passive"


def forest_panels(results: dict) -> tuple[tuple[str, str], ...]:
  """:data:`FOREST_PANELS`, plus :data:`MEDIAL_PANEL` when the results have the medial knee
  impulse (a 3D walker's)."""
  three_d = any(res.metrics.medial_knee_impulse_r is not None for res in results.values())
  return FOREST_PANELS + ((MEDIAL_PANEL,) if three_d else ())


# Figure style: readable at the README's width (one rc context per figure, nothing global).
STYLE: Any = {  # a plain dict for plt.rc_context
  "font.size": 10,
  "axes.titlesize": 11,
  "axes.labelsize": 10,
  "legend.fontsize": 8,
  "xtick.labelsize": 9,
  "ytick.labelsize": 9,
}


def forest_rows(results: dict, baseline: str = FOREST_BASELINE) -> list[dict]:
  """The forest plot's numbers: per controller (not the baseline) and per
  :data:`FOREST_PANELS` column, the walker-level paired change against `baseline` in % of the
  baseline's mean (per stride and per second) with its 95% interval, and whether the row is
  admissible (no more falls than the baseline). Rows in the results' order."""
  base = results[baseline]
  base_falls = int(np.asarray(base.fell).sum())
  rows = []
  for name, res in results.items():
    if name == baseline:
      continue
    row: dict = {
      "controller": name,
      "falls": int(np.asarray(res.fell).sum()),
      "admissible": int(np.asarray(res.fell).sum()) <= base_falls,
    }
    for key, _ in forest_panels(results):
      pair = walker_difference(res, base, key)
      cell: dict[str, dict | None] = {}
      for per in ("per_stride", "per_second"):
        ci = None if pair is None else pair[per]
        if ci is None or not (ci.n >= 2 and ci.baseline_mean):
          cell[per] = None
          continue
        scale = 100.0 / ci.baseline_mean
        cell[per] = {
          "percent": ci.mean * scale,
          "low": ci.ci_low * scale,
          "high": ci.ci_high * scale,
          "walkers": ci.n,
        }
      row[key] = cell
    rows.append(row)
  return rows


def figure_forest(results: dict, path: str, baseline: str = FOREST_BASELINE) -> str | None:
  """The headline: each controller's paired change against `baseline` on the cost measures
  (:func:`forest_panels`) (walker-level 95% CI; filled: per stride, open: per second); rows making more
  walkers fall than the baseline are drawn in grey and marked "not admissible". Returns the
  path, or None when `baseline` is not among the results."""
  if baseline not in results:
    return None
  import matplotlib.pyplot as plt

  rows = forest_rows(results, baseline)
  panels = forest_panels(results)
  n_walkers = len(np.asarray(results[baseline].fell))
  with plt.rc_context(STYLE):
    fig, axes = plt.subplots(
      1, len(panels), figsize=(11 * len(panels) / 3, 0.42 * len(rows) + 1.8), sharey=True
    )
    y = np.arange(len(rows))[::-1]
    for ax, (key, title) in zip(axes, panels):
      ax.axvline(0.0, color="0.3", lw=0.8)
      for yi, row in zip(y, rows):
        color = "C0" if row["admissible"] else "0.6"
        for per, dy, face in (("per_stride", 0.12, color), ("per_second", -0.12, "white")):
          c = row[key][per]
          if c is None:
            continue
          ax.errorbar(
            c["percent"],
            yi + dy,
            xerr=[[c["percent"] - c["low"]], [c["high"] - c["percent"]]],
            fmt="o",
            ms=5,
            color=color,
            mfc=face,
            capsize=2,
            lw=1.2,
          )
      ax.set_title(title)
      ax.set_xlabel(f"change vs {baseline} (%)")
      ax.grid(axis="x", color="0.9")
    labels = [
      r["controller"] + ("" if r["admissible"] else f"\n(not admissible: {r['falls']} fell)")
      for r in rows
    ]
    axes[0].set_yticks(y, labels)
    fig.suptitle(
      f"Paired change against {baseline}, walker-level 95% CI ({n_walkers} walkers); "
      "filled: per stride, open: per second",
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
  return path


def figures(cfg: config_lib.Config, model: IPModel, results: dict, knee_mpc=None) -> None:
  """Fig. 5 (the knee force over the gait cycle, every controller) and, with `knee_mpc` (the
  MPIP knee row's ``(MPCConfig, MPCParams)``), Fig. 4 (its MPC's candidates at one tick)."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  figure_forest(results, os.path.join(cfg.run_dir, "fig_forest.png"))
  knee = knee_channel(cfg)
  grid = np.linspace(0, 100, KNEE_CURVE_POINTS)
  with plt.rc_context(STYLE):
    fig, ax = plt.subplots(figsize=(9.5, 4.5))
    colors = [plt.get_cmap("tab20")(k) for k in range(20)]  # Table 1 has up to 12 rows
    for i, (name, res) in enumerate(results.items()):
      if res.knee_strides:
        mean, sd = res.knee_curve
        color = colors[(2 * i) % 20 + (2 * i) // 20 % 2]
        ls = "-" if name.startswith("mpip") else "--"
        ax.plot(
          grid, mean, lw=1.3, ls=ls, color=color, label=f"{name} ({res.knee_strides} strides)"
        )
        ax.fill_between(grid, mean - sd, mean + sd, color=color, alpha=0.10, lw=0)
    ax.set_xlabel("gait cycle (%), 0 = prosthetic heel strike")
    ax.set_ylabel(f"{knee} (body weights)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), title="solid: MPIP rows")
    ax.set_title("Knee force over the gait cycle (cf. paper Fig. 5)")
    fig.text(
      0.01,
      0.01,
      "Lines: mean over counted strides (all walkers); bands: ±1 sd across those strides.",
      fontsize=8,
      color="0.3",
    )
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(os.path.join(cfg.run_dir, "fig5_knee_force.png"), dpi=120)
    plt.close(fig)
  if "mpip_knee" in results and knee_mpc is not None:
    if results["mpip_knee"].fig4_observations is None:
      print("fig4 skipped: no walker has a counted stride", file=sys.stderr, flush=True)
    else:
      mcfg, mparams = knee_mpc
      figure_candidates(
        cfg,
        model,
        results["mpip_knee"].fig4_observations,
        mcfg,
        mparams,
        body_mass=results["mpip_knee"].body_mass,
      )


def figure_candidates(cfg, model, obs, mcfg, mparams, body_mass=None):
  """Fig. 4: the MPC's candidates at one tick (the filter replayed on `obs`, the sensors of
  the first walker with a counted stride up to its early stance): each candidate's start
  (thin, translucent) and where its projected gradient ended (dashed), the chosen one (red) and
  the IP's mean control (black), as the predicted knee force (body weights, as Fig. 5, with
  `body_mass`; else N) and the prosthesis command over the horizon."""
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
  knee = knee_channel(cfg)
  k = model.layout.index(knee)
  u = model.layout.index(mcfg.cost.control[0])
  scale, unit = (1.0 / (body_mass * 9.81), "body weights") if body_mass else (1.0, "N")
  phase = float(res.phase)
  x = 100 * (phase + np.linspace(0.0, float(mparams.signal_horizon), len(res.grid_phases)))

  def curves(weights):
    t = jax.vmap(lambda v: mpc.trajectories(model, problem, v, res.grid_phases))(weights)
    return np.asarray(t[:, :, k]) * scale, np.asarray(t[:, :, u])

  starts, ends = curves(res.candidate_starts), curves(res.candidate_weights)
  chosen = np.asarray(res.trajectories[:, k]) * scale, np.asarray(res.trajectories[:, u])
  mean = curves(problem.control_mean[None])
  costs = np.asarray(res.candidate_costs)
  with plt.rc_context(STYLE):
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for j, (ax, label) in enumerate(
      zip(axes, (f"predicted {knee} ({unit})", f"{mcfg.cost.control[0]} command (rad)"))
    ):
      for i in range(starts[j].shape[0]):
        ax.plot(x, starts[j][i], color=f"C{i % 10}", lw=0.9, alpha=0.45)
        ax.plot(x, ends[j][i], color=f"C{i % 10}", lw=0.9, ls="--", alpha=0.6)
      ax.plot(x, mean[j][0], "k-", lw=1.5, label="IP mean control")
      ax.plot(x, chosen[j], color="C3", lw=2.4, label="chosen (least cost)")
      ax.plot([], [], color="0.5", lw=0.9, alpha=0.6, label=f"{len(costs)} candidates: start")
      ax.plot([], [], color="0.5", lw=0.9, ls="--", label="candidates: after the solver")
      ax.set_xlabel("gait cycle (%), 0 = prosthetic heel strike")
      ax.set_ylabel(label)
      ax.grid(color="0.92")
    axes[0].legend()
    spread = float(costs.max() - costs.min()) if len(costs) else 0.0
    fig.suptitle(
      f"MPIP knee's MPC at phase {phase:.2f} (cf. paper Fig. 4): candidate cost spread after "
      f"the solver {spread:.3g}"
    )
    fig.tight_layout()
    fig.savefig(os.path.join(cfg.run_dir, "fig4_mpc_candidates.png"), dpi=120)
    plt.close(fig)
