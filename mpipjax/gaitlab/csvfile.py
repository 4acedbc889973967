"""Trial CSV files: one recording per file, one column per signal.

    time,heel_force [N],thigh_angle [deg],knee_force [N],ankle_offset [rad]
    0.00,0.0,21.3,412.0,0.01
    0.01,35.2,21.0,530.4,0.01

The first row names the columns, each optionally followed by its unit in square brackets; a
``time`` column (s, evenly spaced) is required. Every other row is one sample; empty fields,
``nan`` and text are errors naming the line and column (fill gaps before import). A folder of
such files is one trial per file. (A folder of *demonstrations* CSVs, written by
``Demonstrations.save_csv``, has three header rows and a ``meta.json``; ``mpipjax import``
reads it as it is.)
"""

from __future__ import annotations

import csv
import os
import re

import numpy as np

from mpipjax.gaitlab.trial import Trial

__all__ = ["read", "write", "parse_label"]

_LABEL = re.compile(r"^\s*(?P<name>[^\[\]]*?)\s*(\[(?P<unit>[^\[\]]*)\])?\s*$")


def parse_label(label: str, where: str) -> tuple[str, str]:
  """``"knee_force [N]"`` -> ``("knee_force", "N")``; no bracket: no stated unit."""
  m = _LABEL.match(label)
  if m is None or not m.group("name"):
    raise ValueError(f"{where}: bad column label {label!r}; expected 'name' or 'name [unit]'")
  return m.group("name"), (m.group("unit") or "").strip()


def read(path: str | os.PathLike) -> Trial:
  """Read one trial CSV (see the module docstring).

  Raises:
    ValueError: no header, a duplicate or bad label, no ``time`` column, a ragged or
      non-numeric row, uneven time steps.
  """
  path = os.fspath(path)
  with open(path, newline="", encoding="utf-8-sig") as f:
    rows = [r for r in csv.reader(f) if r and any(x.strip() for x in r)]
  if len(rows) < 3:
    raise ValueError(f"{path}: expected a header row and at least 2 sample rows")
  labels = [parse_label(x, f"{path}, column {j + 1}") for j, x in enumerate(rows[0])]
  names = [n for n, _ in labels]
  dup = sorted({n for n in names if names.count(n) > 1})
  if dup:
    raise ValueError(f"{path}: duplicate column names {dup}")
  if "time" not in names:
    if all(x.strip() in ("observed", "latent", "control") for x in rows[1]):
      raise ValueError(
        f"{path}: a demonstrations CSV (names, groups, units rows); import its folder, which "
        "holds meta.json beside it"
      )
    raise ValueError(f"{path}: expected a 'time' column (s); its columns: {names}")
  data = np.empty((len(rows) - 1, len(names)))
  for i, row in enumerate(rows[1:]):
    if len(row) != len(names):
      raise ValueError(f"{path}, line {i + 2}: {len(row)} fields, expected {len(names)}")
    for j, x in enumerate(row):
      try:
        v = float(x)
      except ValueError:
        v = np.nan
      if not np.isfinite(v):
        raise ValueError(
          f"{path}, line {i + 2}, column {names[j]!r}: expected a finite number, got {x!r}"
        )
      data[i, j] = v
  t = data[:, names.index("time")]
  dt = np.diff(t)
  step = float(np.median(dt))
  if not step > 0 or np.max(np.abs(dt - step)) > 1e-3 * step:
    raise ValueError(
      f"{path}: time steps are not even (from {dt.min():.6g} to {dt.max():.6g} s); resample "
      "the file to a fixed rate"
    )
  signals = {n: data[:, j] for j, n in enumerate(names) if n != "time"}
  units = {n: u for n, u in labels if n != "time"}
  return Trial(path, 1.0 / step, signals, units)


def write(path: str | os.PathLike, time, columns: dict[str, np.ndarray], units: dict[str, str]):
  """Write one trial CSV (tests and examples)."""
  with open(path, "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["time"] + [f"{n} [{units[n]}]" if units.get(n) else n for n in columns])
    for i, t in enumerate(np.asarray(time, float)):
      w.writerow([repr(float(t))] + [repr(float(v[i])) for v in columns.values()])
