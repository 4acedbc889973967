"""Biomechanics: gait events, stride segmentation, Newton–Euler inverse dynamics (and the
demonstrations' knee loads estimated by it), statistics."""

from mpipjax.biomech import augment, events, inverse_dynamics, stats, strides
from mpipjax.biomech.events import GaitEvents, detect, gait_events
from mpipjax.biomech.inverse_dynamics import JointLoads, foot_shank, kinematics, segments
from mpipjax.biomech.strides import StrideCut, Strides, cut_strides, resample, segment

__all__ = [
  "augment",
  "events",
  "inverse_dynamics",
  "stats",
  "strides",
  "GaitEvents",
  "detect",
  "gait_events",
  "JointLoads",
  "foot_shank",
  "kinematics",
  "segments",
  "StrideCut",
  "Strides",
  "cut_strides",
  "resample",
  "segment",
]
