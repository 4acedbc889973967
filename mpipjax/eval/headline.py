"""Table 1's headline numbers, a run's comparison with the committed reference, and the few
closing lines a run prints.

The headline (``headline.json`` in every run directory) is, per controller, the walker-level
paired change against quasi-passive on the three cost measures (``report.forest_rows``: % of
the quasi-passive mean with its 95% interval, per stride and per second), its falls, and the
fraction of the best fixed curve's reduction each MPIP row captures. The reference is the same
file committed under ``experiments/results/<name>/`` (:func:`reference_dir`): a run writes into
its own directory (``out_dir``, ``runs/`` by default) and never over the reference, and
:func:`compare` says for each headline number the run's value, the reference's, their
difference and whether the run's value lies within the reference's interval.
"""

from __future__ import annotations

import json
import math
import os

from mpipjax.eval import report

FILE = "headline.json"
VERSION = 1
# The measure each row is judged on first (its cost's), else the prosthetic knee's.
OWN_MEASURE = {
  "mpip_muscle": "muscle_impulse_r",
  "best_fixed_muscle": "muscle_impulse_r",
  "mpip_intact_knee": "knee_contact_impulse_l",
  "best_fixed_intact_knee": "knee_contact_impulse_l",
  "mpip_medial_knee": "medial_knee_impulse_r",
  "best_fixed_medial_knee": "medial_knee_impulse_r",
}
SHORT = {
  "knee_cost_impulse": "knee",
  "knee_contact_impulse_l": "intact knee",
  "muscle_impulse_r": "muscle",
  "medial_knee_impulse_r": "medial knee",
}


def reference_dir(name: str) -> str:
  """``experiments/results/<name>`` of the source tree this package runs from (the committed
  reference results); it may not exist (an installed package, a new config name)."""
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  return os.path.join(root, "experiments", "results", name)


def headline(results: dict, summary: dict) -> dict:
  """The headline numbers of a Table 1 run (`results`: controller -> ``ControllerResult``;
  `summary`: ``report.tabulate``'s dict)."""
  rows = report.forest_rows(results) if report.FOREST_BASELINE in results else []
  captured = [
    {
      "controller": c["controller"],
      "measure": c["measure"],
      "admissible": c["admissible"] and c["yardstick_admissible"],
      "per_stride": _ratio(c["per_stride"]),
      "per_second": _ratio(c["per_second"]),
    }
    for c in summary.get("captured", [])
  ]
  return {
    "version": VERSION,
    "baseline": report.FOREST_BASELINE,
    "rows": rows,
    "captured": captured,
  }


def _ratio(r: dict) -> dict:
  """A ``RatioCI`` dict in % (NaN bounds where the interval is not bounded)."""
  return {
    "percent": 100 * r["estimate"],
    "low": 100 * r["ci_low"] if r["bounded"] else math.nan,
    "high": 100 * r["ci_high"] if r["bounded"] else math.nan,
    "walkers": r["n"],
  }


def save(path: str, head: dict) -> None:
  with open(path, "w") as f:
    json.dump(head, f, indent=1)
    f.write("\n")


def load(path: str) -> dict | None:
  """A headline file, or None where there is none; raises ``ValueError`` for a file that is not
  one (another version, not JSON)."""
  if not os.path.isfile(path):
    return None
  try:
    with open(path) as f:
      head = json.load(f)
  except (OSError, json.JSONDecodeError) as e:
    raise ValueError(f"{path}: not a headline file ({e})") from None
  if not isinstance(head, dict) or head.get("version") != VERSION:
    raise ValueError(f"{path}: headline version {head.get('version')!r}, expected {VERSION}")
  return head


def _cells(head: dict):
  """``(controller, measure, per) -> cell`` of every headline number."""
  out = {}
  for row in head["rows"]:
    for key in report.FOREST_PANELS + (report.MEDIAL_PANEL,):  # the medial one: a 3D walker's
      for per in ("per_stride", "per_second"):
        cell = row.get(key[0], {}).get(per)
        if cell is not None:
          out[(row["controller"], key[0], per)] = cell
  for c in head["captured"]:
    for per in ("per_stride", "per_second"):
      out[(c["controller"], "captured:" + c["measure"], per)] = c[per]
  return out


def compare(run: dict, reference: dict) -> list[dict]:
  """Every headline number present in both: the run's %, the reference's % and interval, the
  difference (percentage points) and whether the run's value lies within the reference's
  95% interval (None where the reference has no bounded interval)."""
  a, b = _cells(run), _cells(reference)
  out = []
  for k in a:
    if k not in b:
      continue
    x, r = a[k], b[k]
    lo, hi = r["low"], r["high"]
    inside = (
      None if not (math.isfinite(lo) and math.isfinite(hi)) else bool(lo <= x["percent"] <= hi)
    )
    out.append(
      {
        "controller": k[0],
        "measure": k[1],
        "per": k[2],
        "run": x["percent"],
        "reference": r["percent"],
        "reference_low": lo,
        "reference_high": hi,
        "difference": x["percent"] - r["percent"],
        "within_reference_ci": inside,
      }
    )
  return out


def _pct(v: float) -> str:
  return "n/a" if not math.isfinite(v) else f"{v:+.1f}%"


def format_comparison(rows: list[dict], per: str = "per_stride") -> list[str]:
  """One line per controller: its own measure's run vs reference (per stride), and the captured
  fractions; a closing count of numbers within the reference's intervals (both measures)."""
  lines = []
  for r in rows:
    if r["per"] != per:
      continue
    own = OWN_MEASURE.get(r["controller"], "knee_cost_impulse")
    if r["measure"] != own and not r["measure"].startswith("captured:"):
      continue
    what = (
      "captured " + SHORT.get(r["measure"][9:], r["measure"][9:])
      if r["measure"].startswith("captured:")
      else SHORT.get(r["measure"], r["measure"])
    )
    ci = (
      f"[{r['reference_low']:+.1f}, {r['reference_high']:+.1f}]"
      if math.isfinite(r["reference_low"])
      else "[no bounded CI]"
    )
    verdict = {True: "within", False: "OUTSIDE", None: "-"}[r["within_reference_ci"]]
    lines.append(
      f"  {r['controller']:24s} {what:17s} run {_pct(r['run']):>7s}  reference "
      f"{_pct(r['reference']):>7s} {ci:17s} diff {r['difference']:+.1f} pp  {verdict}"
    )
  judged = [r for r in rows if r["within_reference_ci"] is not None]
  inside = sum(r["within_reference_ci"] for r in judged)
  lines.append(
    f"  {inside} of {len(judged)} headline numbers (per stride and per second) lie within the "
    "reference's 95% intervals"
  )
  return lines


def closing_lines(head: dict, files: list[str]) -> list[str]:
  """The few lines a run ends with: the captured fractions and each MPIP and best-fixed row on
  its own measure (per stride, with CIs), and the files written."""
  lines = []
  for row in head["rows"]:
    name = row["controller"]
    if not (name.startswith("mpip") or name.startswith("best_fixed")):
      continue
    key = OWN_MEASURE.get(name, "knee_cost_impulse")
    c = row.get(key, {}).get("per_stride")
    if c is None:
      continue
    flag = "" if row["admissible"] else f" (not admissible: {row['falls']} fell)"
    lines.append(
      f"  {name:24s} {SHORT[key]:12s} {_pct(c['percent'])} [{c['low']:+.1f}, {c['high']:+.1f}] "
      f"vs {head['baseline']}{flag}"
    )
  for c in head["captured"]:
    p = c["per_stride"]
    ci = f"[{p['low']:+.1f}, {p['high']:+.1f}]" if math.isfinite(p["low"]) else "[no bounded CI]"
    lines.append(
      f"  {c['controller']:24s} captures {_pct(p['percent'])} {ci} of the best fixed curve's "
      f"reduction ({SHORT.get(c['measure'], c['measure'])})"
    )
  lines.append("  files: " + ", ".join(files))
  return lines
