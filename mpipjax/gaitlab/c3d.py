"""C3D files through ezc3d: marker (and model-output) points, analog channels, force plates and
gait events.

Signals of the :class:`~mpipjax.gaitlab.trial.Trial`, at the point (frame) rate:

* each point ``<label>`` (``POINT:LABELS``) as ``<label>_x``, ``<label>_y``, ``<label>_z`` in
  ``POINT:UNITS``, or in ``ANGLE_UNITS`` / ``FORCE_UNITS`` / ``MOMENT_UNITS`` /
  ``POWER_UNITS`` for the points listed in ``POINT:ANGLES`` / ``FORCES`` / ``MOMENTS`` /
  ``POWERS`` (model outputs such as Plug-in Gait's joint angles); a marker gap is NaN;
* each analog channel ``<label>`` (``ANALOG:LABELS``, ``ANALOG:UNITS``), and each force plate
  ``k`` (1-based) as ``fp<k>_force_{x,y,z}``, ``fp<k>_moment_{x,y,z}`` and
  ``fp<k>_cop_{x,y,z}`` in the lab frame, as ezc3d's force-platform module computes them
  (forces and moments times ``gaitlab.force_plate_sign``: ezc3d gives the load on the plate,
  the subject receives its opposite). Analog samples are taken at the frames' instants (the
  first of each frame's analog subframes); filter them before export if they carry content
  above half the frame rate;
* events: ``EVENT:LABELS`` "Foot Strike" (or "Heel Strike") with ``EVENT:CONTEXTS`` "Right" /
  "Left" become ``heel_strike_r`` / ``heel_strike_l`` at sample ``round(t * rate) -
  first_frame``, with ``t`` from ``EVENT:TIMES`` (minutes, seconds).
"""

from __future__ import annotations

import os

import numpy as np

from mpipjax.gaitlab.trial import Trial

__all__ = ["read", "HEEL_STRIKE_LABELS"]

HEEL_STRIKE_LABELS = ("foot strike", "heel strike")
_CONTEXT_SIDE = {"right": "r", "left": "l"}


def _ezc3d():
  try:
    import ezc3d
  except ImportError:
    raise ValueError(
      "reading C3D files needs ezc3d: pip install 'mpipjax[gaitlab]' (or pip install ezc3d)"
    ) from None
  return ezc3d


def _values(group: dict, key: str, default=()):
  entry = group.get(key)
  return default if entry is None else entry["value"]


def _labels(group: dict) -> list[str]:
  out = list(_values(group, "LABELS"))
  i = 2
  while f"LABELS{i}" in group:  # C3D splits long label lists into LABELS2, LABELS3, ...
    out += list(group[f"LABELS{i}"]["value"])
    i += 1
  return [str(x).strip() for x in out]


def _first(group: dict, key: str, default: str) -> str:
  v = list(_values(group, key))
  return str(v[0]).strip() if v else default


def read(path: str | os.PathLike, force_plate_sign: float = -1.0) -> Trial:
  """Read a C3D file into a :class:`Trial` (see the module docstring).

  Raises:
    ValueError: ezc3d missing or unable to read the file, duplicate signal names, an event
      outside the recording.
  """
  path = os.fspath(path)
  ezc3d = _ezc3d()
  try:
    c = ezc3d.c3d(path, extract_forceplat_data=True)
  except Exception as e:  # ezc3d raises RuntimeError / IOError of its own kinds
    raise ValueError(f"{path}: ezc3d cannot read it as C3D ({e})") from None
  params, data = c["parameters"], c["data"]
  point_group, analog_group = params["POINT"], params.get("ANALOG", {})
  points, analogs = data["points"], data["analogs"]
  n_points, n_frames = points.shape[1], points.shape[2]
  if n_points and n_frames:
    rate = float(c["header"]["points"]["frame_rate"])
    ratio = max(1, analogs.shape[2] // n_frames) if analogs.size else 1
  else:  # an analog-only file: its analog samples are the frames
    rate = float(c["header"]["analogs"]["frame_rate"])
    n_frames, ratio = analogs.shape[2], 1
  signals: dict[str, np.ndarray] = {}
  units: dict[str, str] = {}

  def add(name, values, unit):
    if name in signals:
      raise ValueError(f"{path}: two signals named {name!r} (C3D labels must be unique)")
    signals[name] = np.asarray(values, np.float64)
    units[name] = unit

  default_unit = _first(point_group, "UNITS", "mm")
  kind_unit = {}
  for kind, unit_key, default in (
    ("ANGLES", "ANGLE_UNITS", "deg"),
    ("FORCES", "FORCE_UNITS", "N"),
    ("MOMENTS", "MOMENT_UNITS", "Nmm"),
    ("POWERS", "POWER_UNITS", "W"),
  ):
    for label in _values(point_group, kind):
      kind_unit[str(label).strip()] = _first(point_group, unit_key, default)
  for j, label in enumerate(_labels(point_group)[:n_points]):
    for a, axis in enumerate("xyz"):
      add(f"{label}_{axis}", points[a, j, :], kind_unit.get(label, default_unit))
  analog_units = [str(u).strip() for u in _values(analog_group, "UNITS")]
  for j, label in enumerate(_labels(analog_group)[: analogs.shape[1]]):
    add(label, analogs[0, j, ::ratio][:n_frames], analog_units[j] if j < len(analog_units) else "")
  for k, plate in enumerate(data.get("platform", []), start=1):
    for key, kind in (("force", "force"), ("moment", "moment"), ("center_of_pressure", "cop")):
      unit = plate["unit_position" if kind == "cop" else f"unit_{kind}"]
      sign = 1.0 if kind == "cop" else force_plate_sign
      for a, axis in enumerate("xyz"):
        add(f"fp{k}_{kind}_{axis}", sign * plate[key][a, ::ratio][:n_frames], str(unit).strip())
  return Trial(path, rate, signals, units, _events(c, params, rate, n_frames, path))


def _events(c, params, rate: float, n_frames: int, path: str) -> dict[str, np.ndarray]:
  group = params.get("EVENT")
  if group is None or not int(np.asarray(_values(group, "USED", [0])).reshape(-1)[0]):
    return {}
  times = np.asarray(_values(group, "TIMES"), float).reshape(2, -1)
  seconds = times[0] * 60.0 + times[1]
  labels = [str(x).strip().lower() for x in _values(group, "LABELS")]
  contexts = [str(x).strip().lower() for x in _values(group, "CONTEXTS")]
  first = int(c["header"]["points"]["first_frame"])
  out: dict[str, list[int]] = {}
  for t, label, context in zip(seconds, labels, contexts):
    if label not in HEEL_STRIKE_LABELS or context not in _CONTEXT_SIDE:
      continue  # other events (foot off, general) do not cut strides
    i = int(round(t * rate)) - first
    if not 0 <= i < n_frames:
      raise ValueError(
        f"{path}: a {context} {label!r} event at {t:.3f} s lies outside the recording "
        f"(frames {first} to {first + n_frames - 1}); fix the events or set "
        "gaitlab.strides.events = 'force'"
      )
    out.setdefault(f"heel_strike_{_CONTEXT_SIDE[context]}", []).append(i)
  return {k: np.unique(np.array(v, np.int64)) for k, v in out.items()}


def write(
  path: str | os.PathLike,
  rate: float,
  points: dict[str, np.ndarray],
  point_unit: str = "mm",
  angles: dict[str, np.ndarray] | None = None,
  analogs: dict[str, tuple[np.ndarray, str]] | None = None,
  analog_ratio: int = 1,
  plates: tuple[tuple[np.ndarray, np.ndarray], ...] = (),
  events: tuple[tuple[float, str, str], ...] = (),
) -> None:
  """Write a C3D file with ezc3d (tests and examples; the reverse of :func:`read`).

  Args:
    path: the ``.c3d`` file.
    rate: frame rate (Hz).
    points: marker label -> ``(T, 3)`` positions in `point_unit`.
    angles: model-output angle label -> ``(T, 3)`` in degrees (``POINT:ANGLES``).
    analogs: analog label -> ``((T * analog_ratio,), unit)``.
    analog_ratio: analog samples per frame.
    plates: per type-2 force plate, ``(grf, cop)``: the ground reaction force on the subject
      ``(T * analog_ratio, 3)`` (N) and its centre of pressure on the plate's surface
      ``(T * analog_ratio, 3)`` in `point_unit`, in the lab frame (z up); the plate lies at
      ``z = 0`` centred on the origin, 2 x 1 m, and stores the load on the plate (the reaction's
      opposite) with zero free moment.
    events: ``(time s, context "Right" / "Left", label "Foot Strike")``.
  """
  ezc3d = _ezc3d()
  angles = angles or {}
  analogs = dict(analogs or {})
  labels = list(points) + list(angles)
  frames = next(iter(points.values())).shape[0]
  pts = np.ones((4, len(labels), frames))
  for j, label in enumerate(labels):
    pts[:3, j, :] = np.asarray({**points, **angles}[label], float).T
  # The plate frame of the corners below: x forward, y and z flipped.
  flip = np.array([1.0, -1.0, -1.0])
  for k, (grf, cop) in enumerate(plates, start=1):
    f_plate = -np.asarray(grf, float) * flip  # the load on the plate, in its frame
    c = np.asarray(cop, float) * flip  # COP relative to the plate centre, plate frame
    fz = f_plate[:, 2]
    my, mx = -c[:, 0] * fz, c[:, 1] * fz
    mz = c[:, 0] * f_plate[:, 1] - c[:, 1] * f_plate[:, 0]  # no free moment
    moment_unit = {"mm": "Nmm", "m": "Nm"}[point_unit]
    for name, v in zip("Fx Fy Fz".split(), f_plate.T):
      analogs[f"{name}{k}"] = (v, "N")
    for name, v in zip("Mx My Mz".split(), (mx, my, mz)):
      analogs[f"{name}{k}"] = (v, moment_unit)
  c = ezc3d.c3d()
  point = c["parameters"]["POINT"]
  point["RATE"]["value"] = np.array([float(rate)])
  point["LABELS"]["value"] = labels
  point["UNITS"]["value"] = [point_unit]
  c["data"]["points"] = pts
  if angles:
    c.add_parameter("POINT", "ANGLES", list(angles))
    c.add_parameter("POINT", "ANGLE_UNITS", "deg")
  analog = c["parameters"]["ANALOG"]
  analog["RATE"]["value"] = np.array([float(rate * analog_ratio)])
  analog["LABELS"]["value"] = list(analogs)
  analog["UNITS"]["value"] = [u for _, u in analogs.values()]
  c["data"]["analogs"] = (
    np.stack([np.asarray(v, float) for v, _ in analogs.values()])[None]
    if analogs
    else np.zeros((1, 0, frames * analog_ratio))
  )
  if plates:
    names = list(analogs)
    fp = c["parameters"]["FORCE_PLATFORM"]
    n = len(plates)
    half_x, half_y = {"mm": (1000.0, 500.0), "m": (1.0, 0.5)}[point_unit]
    # ezc3d's plate axes: x = c1 - c2, y = c1 - c4, z = x cross y: here x forward, y and z
    # flipped (z into the floor, as real plates are mounted)
    corners = np.array(
      [[half_x, -half_y, 0], [-half_x, -half_y, 0], [-half_x, half_y, 0], [half_x, half_y, 0]]
    ).T
    fp["USED"]["value"] = np.array([n])
    fp["TYPE"]["value"] = np.full(n, 2)
    fp["CHANNEL"]["value"] = np.array(
      [
        [names.index(f"{q}{k}") + 1 for q in ("Fx", "Fy", "Fz", "Mx", "My", "Mz")]
        for k in range(1, n + 1)
      ]
    ).T
    fp["CORNERS"]["value"] = np.repeat(corners[:, :, None], n, axis=2)
    fp["ORIGIN"]["value"] = np.zeros((3, n))
    fp["CAL_MATRIX"]["value"] = np.zeros((6, 6, n))
  for t, context, label in events:
    c.add_event([0, float(t)], context, label)
  c.write(os.fspath(path))
