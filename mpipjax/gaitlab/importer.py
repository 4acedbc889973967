"""``mpipjax import``: gait-lab trials into one demonstrations file.

    demos, summary = import_demonstrations(["lab/trial01.c3d", "lab/ik.mot+lab/grf.mot"], cfg.gaitlab)
    demos.save_npz("runs/lab/demos.npz")          # what `mpipjax train --demos` reads

An input is a file (``.c3d``, ``.mot``, ``.sto``, ``.csv``: one trial), several files of one
trial joined with ``+`` (the later ones interpolated onto the first's time base), or a folder:
one trial per file of those kinds in it (sorted by name), or, where it holds ``meta.json``, a
folder of demonstrations CSVs (``Demonstrations.save_csv``), taken as it is. Each trial: the
knee load by inverse dynamics added where configured, resampled to ``gaitlab.rate`` where set,
the channels mapped (:mod:`~mpipjax.gaitlab.mapping`), cut into strides at heel strikes
(:mod:`~mpipjax.gaitlab.segmentation`). Everything is NumPy and raises ``ValueError`` naming
the input or the config key before anything enters JAX.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from mpipjax.config import GaitlabConfig
from mpipjax.data import Demonstrations, Schema
from mpipjax.gaitlab import c3d, csvfile, knee_load, mapping, opensim, segmentation
from mpipjax.gaitlab.trial import Trial, join

__all__ = ["SUFFIXES", "TrialSummary", "read_file", "read_trial", "expand", "trial_strides"]

SUFFIXES = (".c3d", ".mot", ".sto", ".csv")


class TrialSummary(NamedTuple):
  """What one input gave: its source, samples and rate, the heel strikes found (and from what),
  the strides kept and those outside the configured durations."""

  source: str
  samples: int
  rate: float
  heel_strikes: int
  segmented_by: str
  strides: int
  left_out: int


def read_file(path: str, cfg: GaitlabConfig) -> Trial:
  """One file as a :class:`Trial`, by its suffix."""
  if not os.path.exists(path):
    raise ValueError(f"import: no such file {path!r}")
  if os.path.isdir(path):
    raise ValueError(f"import: {path!r} is a folder; only files can be joined with '+'")
  ext = os.path.splitext(path)[1].lower()
  if ext == ".c3d":
    return c3d.read(path, cfg.force_plate_sign)
  if ext in (".mot", ".sto"):
    return opensim.read(path)
  if ext == ".csv":
    return csvfile.read(path)
  raise ValueError(
    f"import: {path!r} has suffix {ext or '(none)'}; expected one of {', '.join(SUFFIXES)} or a "
    "folder of them"
  )


def read_trial(spec: str, cfg: GaitlabConfig) -> Trial:
  """A trial from one file or several joined with ``+``."""
  return join([read_file(p, cfg) for p in spec.split("+")])


def expand(inputs: Sequence[str]) -> list[tuple[str, str]]:
  """``(kind, spec)`` of every trial: ``("trial", "a.c3d")`` or ``("demos", folder)``."""
  if not inputs:
    raise ValueError("import: name at least one trial file or folder")
  out = []
  for spec in inputs:
    if "+" not in spec and os.path.isdir(spec):
      if os.path.isfile(os.path.join(spec, "meta.json")):
        out.append(("demos", spec))
        continue
      files = sorted(
        os.path.join(spec, f)
        for f in os.listdir(spec)
        if os.path.splitext(f)[1].lower() in SUFFIXES
      )
      if not files:
        raise ValueError(
          f"import: folder {spec!r} holds no {', '.join(SUFFIXES)} files (nor a demonstrations "
          "meta.json)"
        )
      out += [("trial", f) for f in files]
    else:
      out.append(("trial", spec))
  return out


def trial_strides(trial: Trial, cfg: GaitlabConfig) -> tuple[list[np.ndarray], TrialSummary]:
  """The strides of one trial, each ``(T_k, D)`` in the mapping's channels, and its summary.

  Raises:
    ValueError: a mapping or segmentation problem, or no stride in the trial.
  """
  trial = knee_load.with_knee_loads(trial, cfg.inverse_dynamics)
  if cfg.rate is not None:
    trial = trial.resampled(cfg.rate)
  values = mapping.channel_matrix(trial, cfg.channels)
  strikes = segmentation.heel_strikes(trial, cfg.strides)
  start, stop, left_out = segmentation.stride_bounds(strikes.samples, trial.rate, cfg.strides)
  if not start.size:
    s = cfg.strides
    raise ValueError(
      f"{trial.source}: no stride of {s.min_stride:g}-{s.max_stride:g} s between its "
      f"{strikes.samples.size} {s.side} heel strike(s) (from {strikes.source}); check "
      "gaitlab.strides (force, threshold, min_stride, max_stride)"
    )
  strides = [values[a : b + 1] for a, b in zip(start, stop)]
  summary = TrialSummary(
    trial.source,
    trial.length,
    trial.rate,
    int(strikes.samples.size),
    strikes.source,
    len(strides),
    left_out,
  )
  return strides, summary


def import_demonstrations(
  inputs: Sequence[str], cfg: GaitlabConfig
) -> tuple[Demonstrations, list[TrialSummary]]:
  """All inputs' strides as one :class:`~mpipjax.data.Demonstrations` (see the module
  docstring), with one summary per input.

  Raises:
    ValueError: a missing or unreadable input, a bad mapping or unit, NaNs, no stride, inputs
      of different rates (set ``gaitlab.rate``) or different channels.
  """
  trajs: list[np.ndarray] = []
  summaries: list[TrialSummary] = []
  schema: Schema | None = None
  rates: dict[float, str] = {}
  for kind, spec in expand(inputs):
    if kind == "demos":
      d = Demonstrations.load_csv(spec)
      if cfg.channels and d.schema != mapping.schema(cfg.channels):
        raise ValueError(
          f"import: demonstrations folder {spec!r} has channels {list(d.schema.names)}, the "
          f"mapping {[c.name for c in cfg.channels]}"
        )
      s, parts, rate = d.schema, list(d.trajectories), d.sample_rate
      n = int(d.lengths.sum())
      summaries.append(TrialSummary(spec, n, rate, 0, "demonstrations", len(parts), 0))
    else:
      s = mapping.schema(cfg.channels)
      parts, summary = trial_strides(read_trial(spec, cfg), cfg)
      rate = summary.rate
      summaries.append(summary)
    if schema is not None and s != schema:
      raise ValueError(f"import: {spec!r} has channels {list(s.names)}, others {schema.names}")
    schema = s
    rates.setdefault(round(rate, 9), spec)
    if len(rates) > 1:
      listed = ", ".join(f"{r:g} Hz ({src})" for r, src in rates.items())
      raise ValueError(
        f"gaitlab.rate: the inputs have different rates ({listed}); set gaitlab.rate to "
        "resample them to one"
      )
    trajs += parts
  assert schema is not None
  if len(trajs) < 2:
    raise ValueError(
      f"import: {len(trajs)} stride(s) in all inputs; an interaction primitive needs at least 2"
    )
  return Demonstrations(schema, tuple(trajs), next(iter(rates))), summaries
