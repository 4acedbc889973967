"""Units of gait-lab signals and their conversion to the demonstrations' SI units.

A unit is a name with a dimension and a factor to the dimension's SI unit: ``mm`` is a length,
``1e-3`` m. Conversion multiplies by the ratio of the factors; a unit of another dimension, or
one this table does not know, is a ``ValueError`` naming where the unit was given.
"""

from __future__ import annotations

import math

# name -> (dimension, factor to SI); names are compared without spaces, case-sensitively
# except where listed twice (mm and MM are both seen in C3D files).
_UNITS: dict[str, tuple[str, float]] = {
  "m": ("length", 1.0),
  "cm": ("length", 1e-2),
  "mm": ("length", 1e-3),
  "MM": ("length", 1e-3),
  "rad": ("angle", 1.0),
  "deg": ("angle", math.pi / 180),
  "degrees": ("angle", math.pi / 180),
  "°": ("angle", math.pi / 180),
  "N": ("force", 1.0),
  "kN": ("force", 1e3),
  "N·m": ("moment", 1.0),
  "Nm": ("moment", 1.0),
  "N.m": ("moment", 1.0),
  "N*m": ("moment", 1.0),
  "N·mm": ("moment", 1e-3),
  "Nmm": ("moment", 1e-3),
  "N.mm": ("moment", 1e-3),
  "N*mm": ("moment", 1e-3),
  "m/s": ("velocity", 1.0),
  "mm/s": ("velocity", 1e-3),
  "m/s^2": ("acceleration", 1.0),
  "m/s²": ("acceleration", 1.0),
  "mm/s^2": ("acceleration", 1e-3),
  "g": ("acceleration", 9.80665),
  "rad/s": ("angular velocity", 1.0),
  "deg/s": ("angular velocity", math.pi / 180),
  "°/s": ("angular velocity", math.pi / 180),
  "W": ("power", 1.0),
  "s": ("time", 1.0),
  "ms": ("time", 1e-3),
  "kg": ("mass", 1.0),
  "V": ("voltage", 1.0),
  "mV": ("voltage", 1e-3),
  "": ("dimensionless", 1.0),
  "1": ("dimensionless", 1.0),
  "-": ("dimensionless", 1.0),
}


def known() -> list[str]:
  """The unit names this table knows."""
  return [u for u in _UNITS if u]


def _lookup(unit: str, what: str) -> tuple[str, float]:
  key = unit.replace(" ", "")
  if key not in _UNITS:
    raise ValueError(f"{what}: unknown unit {unit!r}; known units: {', '.join(known())}")
  return _UNITS[key]


def factor(source: str, target: str, what: str) -> float:
  """The factor that turns a value in `source` into one in `target`.

  Raises:
    ValueError: an unknown unit, or units of different dimensions (named with `what`).
  """
  dim_s, f_s = _lookup(source, what)
  dim_t, f_t = _lookup(target, what)
  if dim_s != dim_t:
    raise ValueError(
      f"{what}: cannot convert {source!r} ({dim_s}) to {target!r} ({dim_t}); set a "
      f"{dim_t} unit or the signal's source_unit"
    )
  return f_s / f_t


def dimension(unit: str, what: str) -> str:
  """The dimension of `unit` ("length", "force", ...)."""
  return _lookup(unit, what)[0]
