"""OpenSim storage files (``.mot``, ``.sto``): coordinates, ground reaction forces, joint
reaction results. Our own reader of the plain-text format (no OpenSim at run time):

    Coordinates                 an optional name line
    version=1                   key=value header lines (nRows, nColumns, inDegrees, ...)
    nRows=101
    nColumns=3
    inDegrees=yes
    endheader
    time    knee_angle_r    ground_force_vy
    0.00    5.1             702.3
    ...

Columns are separated by tabs or spaces; the first column is ``time`` (s) and must be evenly
spaced. Units follow OpenSim's conventions by column name: ``*_tx/_ty/_tz`` coordinates m,
``*force_v[xyz]`` N, ``*force_p[xyz]`` m, ``*torque_[xyz]`` N·m, joint-reaction ``*_f[xyz]`` N,
``*_m[xyz]`` N·m, ``*_p[xyz]`` m; every other column is an angle in degrees where the header
says ``inDegrees=yes``, in radians where ``inDegrees=no``, and has no stated unit otherwise
(give the mapping's ``source_unit``).
"""

from __future__ import annotations

import os
import re

import numpy as np

from mpipjax.gaitlab.trial import Trial

__all__ = ["read", "write", "column_unit"]

_RULES = (
  (re.compile(r"_t[xyz]$"), "m"),
  (re.compile(r"force_v[xyz]$"), "N"),
  (re.compile(r"force_p[xyz]$"), "m"),
  (re.compile(r"torque_[xyz]$"), "N·m"),
  (re.compile(r"_f[xyz]$"), "N"),
  (re.compile(r"_m[xyz]$"), "N·m"),
  (re.compile(r"_p[xyz]$"), "m"),
)


def column_unit(name: str, in_degrees: bool | None) -> str:
  """The unit of column `name` by OpenSim's naming conventions (see the module docstring)."""
  for pattern, unit in _RULES:
    if pattern.search(name):
      return unit
  if in_degrees is None:
    return ""
  return "deg" if in_degrees else "rad"


def read(path: str | os.PathLike) -> Trial:
  """Read a ``.mot`` / ``.sto`` file into a :class:`Trial` (no events).

  Raises:
    ValueError: no ``endheader`` line, a header count that disagrees with the data, a
      non-numeric or ragged row, no ``time`` first column, or uneven time steps; each message
      names the file and the line.
  """
  path = os.fspath(path)
  with open(path, encoding="utf-8", errors="replace") as f:
    lines = f.read().splitlines()
  header: dict[str, str] = {}
  end = None
  for i, line in enumerate(lines):
    text = line.strip()
    if text.lower() == "endheader":
      end = i
      break
    if "=" in text:
      k, v = text.split("=", 1)
      header[k.strip().lower()] = v.strip()
  if end is None:
    raise ValueError(f"{path}: not an OpenSim storage file (no 'endheader' line)")
  rest = [(i + 1, ln) for i, ln in enumerate(lines) if i > end and ln.strip()]
  if not rest:
    raise ValueError(f"{path}: no column labels after 'endheader'")
  labels = rest[0][1].split("\t") if "\t" in rest[0][1] else rest[0][1].split()
  labels = [lb.strip() for lb in labels]
  if labels[0].lower() != "time":
    raise ValueError(f"{path}: expected 'time' as the first column label, got {labels[0]!r}")
  dup = sorted({lb for lb in labels if labels.count(lb) > 1})
  if dup:
    raise ValueError(f"{path}: duplicate column labels {dup}")
  rows = []
  for lineno, ln in rest[1:]:
    parts = ln.split()
    if len(parts) != len(labels):
      raise ValueError(
        f"{path}, line {lineno}: {len(parts)} values, expected {len(labels)} (one per label)"
      )
    try:
      rows.append([float(p) for p in parts])
    except ValueError:
      raise ValueError(
        f"{path}, line {lineno}: a value is not a number: {ln.strip()[:80]!r}"
      ) from None
  data = np.array(rows, np.float64).reshape(-1, len(labels))
  for key, n in (("nrows", data.shape[0]), ("ncolumns", len(labels))):
    if key in header and header[key].isdigit() and int(header[key]) != n:
      raise ValueError(f"{path}: header says {key}={header[key]}, the file has {n}")
  rate = _rate(data[:, 0], path)
  flag = header.get("indegrees", "").lower()
  in_degrees = True if flag == "yes" else False if flag == "no" else None
  signals = {lb: data[:, j] for j, lb in enumerate(labels) if j > 0}
  units = {lb: column_unit(lb, in_degrees) for lb in signals}
  return Trial(path, rate, signals, units)


def _rate(time: np.ndarray, path: str) -> float:
  if time.shape[0] < 2:
    raise ValueError(f"{path}: needs at least 2 rows, got {time.shape[0]}")
  if not np.all(np.isfinite(time)):
    raise ValueError(f"{path}: the time column has non-finite values")
  dt = np.diff(time)
  step = float(np.median(dt))
  if not step > 0 or np.max(np.abs(dt - step)) > 1e-3 * step:
    raise ValueError(
      f"{path}: time steps are not even (from {dt.min():.6g} to {dt.max():.6g} s); resample "
      "the file to a fixed rate"
    )
  return 1.0 / step


def write(
  path: str | os.PathLike,
  time,
  columns: dict[str, np.ndarray],
  name: str = "mpipjax",
  in_degrees: bool = True,
) -> None:
  """Write a ``.mot`` / ``.sto`` file in OpenSim's layout (tests and examples)."""
  time = np.asarray(time, float)
  labels = ["time", *columns]
  data = np.column_stack([time, *(np.asarray(v, float) for v in columns.values())])
  with open(path, "w") as f:
    f.write(f"{name}\nversion=1\nnRows={data.shape[0]}\nnColumns={data.shape[1]}\n")
    f.write(f"inDegrees={'yes' if in_degrees else 'no'}\nendheader\n")
    f.write("\t".join(labels) + "\n")
    for row in data:
      f.write("\t".join(repr(float(x)) for x in row) + "\n")
