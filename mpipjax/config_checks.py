"""Value checks of the config sections (`mpipjax.config`, `mpipjax.tune.config`).

A leaf module: it imports only the standard library and nothing of mpipjax, so that both config
modules use it without importing each other (``mpipjax.config`` imports ``mpipjax.tune.config``
for its ``[tune]`` section). Each check reads ``getattr(obj, name)`` of a section instance and
raises ``ValueError`` naming the key as ``<section>.<name>: expected ..., got <value>``.

The sections of ``mpipjax.config`` are built from TOML by ``from_dict``, which has already
coerced each value to its field's type: :func:`positive`, :func:`nonnegative`, :func:`finite`
and :func:`fraction` check ranges only. ``TuneConfig`` is also built directly in Python (the
tuner's scripts, tests): :func:`integer`, :func:`number` and :func:`finite_number` check the
type as well (a bool is no number).
"""

from __future__ import annotations

import math


def positive(obj, section: str, *names: str) -> None:
  """Each of `names` is > 0."""
  for n in names:
    v = getattr(obj, n)
    if not v > 0:
      raise ValueError(f"{section}.{n}: expected a positive value, got {v!r}")


def nonnegative(obj, section: str, *names: str) -> None:
  """Each of `names` is >= 0."""
  for n in names:
    v = getattr(obj, n)
    if not v >= 0:
      raise ValueError(f"{section}.{n}: expected a value >= 0, got {v!r}")


def finite(obj, section: str, *names: str) -> None:
  """Each of `names` is finite, or None."""
  for n in names:
    v = getattr(obj, n)
    if v is not None and not math.isfinite(v):
      raise ValueError(f"{section}.{n}: expected a finite number, got {v!r}")


def fraction(obj, section: str, *names: str) -> None:
  """Each of `names` lies in [0, 1]."""
  for n in names:
    v = getattr(obj, n)
    if not 0.0 <= v <= 1.0:
      raise ValueError(f"{section}.{n}: expected a number in [0, 1], got {v!r}")


def _is_real(v) -> bool:
  """An int or float (not a bool) that is finite."""
  return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def integer(obj, section: str, name: str, minimum: int) -> None:
  """`name` is an int (not a bool) >= `minimum`."""
  v = getattr(obj, name)
  if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
    what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
    raise ValueError(f"{section}.{name}: expected {what}, got {v!r}")


def number(obj, section: str, name: str, *, positive: bool = False) -> None:
  """`name` is a finite real number, > 0 with `positive`, else >= 0."""
  v = getattr(obj, name)
  if not (_is_real(v) and (v > 0 if positive else v >= 0)):
    what = "a positive number" if positive else "a number >= 0"
    raise ValueError(f"{section}.{name}: expected {what}, got {v!r}")


def finite_number(obj, section: str, *names: str) -> None:
  """Each of `names` is a finite real number (of any sign)."""
  for n in names:
    v = getattr(obj, n)
    if not _is_real(v):
      raise ValueError(f"{section}.{n}: expected a finite number, got {v!r}")
