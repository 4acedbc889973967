"""Gait-lab data in: C3D (ezc3d), OpenSim ``.mot`` / ``.sto`` and CSV trials mapped onto the
demonstrations' channels (``[gaitlab]``), cut into strides at heel strikes, with the knee load
by inverse dynamics where no simulator reports it. ``mpipjax import`` runs
:func:`import_demonstrations` and writes the NPZ that ``mpipjax train --demos`` reads."""

from mpipjax.gaitlab import c3d, csvfile, knee_load, mapping, opensim, segmentation, units
from mpipjax.gaitlab.importer import TrialSummary, import_demonstrations, read_trial
from mpipjax.gaitlab.trial import Trial, join

__all__ = [
  "c3d",
  "csvfile",
  "knee_load",
  "mapping",
  "opensim",
  "segmentation",
  "units",
  "Trial",
  "TrialSummary",
  "import_demonstrations",
  "join",
  "read_trial",
]
