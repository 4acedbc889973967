"""The config tree as text: a resolved config as TOML, and every key with its meaning.

``mpipjax config show`` prints :func:`to_toml` of the resolved config (a file that
:func:`mpipjax.config.load` reads back to the same config); ``--keys`` prints :func:`keys`:
every key, its type, its value and its meaning, taken from the ``Attributes:`` section of the
docstring of the dataclass that holds it (so the list cannot drift from the code). A key
without an entry there says so.

TOML has no null: a key whose value is none is written as a comment (leaving it out keeps none).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import re
import typing
from typing import Any, NamedTuple

from mpipjax import config as config_lib

__all__ = ["to_toml", "keys", "format_keys", "Key", "attribute_docs", "UNDOCUMENTED"]

UNDOCUMENTED = "(no entry in its section's docstring)"


def _scalar(v) -> str:
  if isinstance(v, bool):
    return "true" if v else "false"
  if isinstance(v, int):
    return str(v)
  if isinstance(v, float):
    if math.isnan(v):
      return "nan"
    if math.isinf(v):
      return "inf" if v > 0 else "-inf"
    return repr(v)
  if isinstance(v, str):
    return json.dumps(v, ensure_ascii=False)  # a JSON string is a TOML basic string
  if isinstance(v, (list, tuple)):
    return "[" + ", ".join(_scalar(x) for x in v) + "]"
  raise TypeError(f"no TOML form for {v!r}")


def _is_table_list(v) -> bool:
  return isinstance(v, tuple) and bool(v) and all(dataclasses.is_dataclass(x) for x in v)


def _section(obj, prefix: str, out: list[str]) -> None:
  tables, table_lists = [], []
  for f in dataclasses.fields(obj):
    v = getattr(obj, f.name)
    if dataclasses.is_dataclass(v):
      tables.append((f.name, v))
    elif _is_table_list(v):
      table_lists.append((f.name, v))
    elif v is None:
      out.append(f"# {f.name}: none")
    else:
      out.append(f"{f.name} = {_scalar(v)}")
  for name, items in table_lists:
    for item in items:
      out.append("")
      out.append(f"[[{prefix}{name}]]")
      _section(item, f"{prefix}{name}.", out)
  for name, v in tables:
    out.append("")
    out.append(f"[{prefix}{name}]")
    _section(v, f"{prefix}{name}.", out)


def to_toml(cfg) -> str:
  """`cfg` (a config dataclass) as TOML text that :func:`mpipjax.config.load` reads back."""
  out: list[str] = []
  _section(cfg, "", out)
  return "\n".join(out).strip() + "\n"


def _split_entry(line: str) -> tuple[str, str, str]:
  """``"a, b (0: none): text"`` -> ``("a, b (0: none)", ":", "text")``: at the first colon
  outside parentheses."""
  depth = 0
  for i, ch in enumerate(line):
    depth += (ch == "(") - (ch == ")")
    if ch == ":" and depth == 0:
      return line[:i], ":", line[i + 1 :]
  return line, "", ""


def attribute_docs(cls) -> dict[str, str]:
  """Field name -> its text in the ``Attributes:`` section of `cls`'s docstring (Google
  style; ``a, b: text`` documents both)."""
  doc = inspect.getdoc(cls) or ""
  lines = doc.splitlines()
  try:
    start = next(i for i, ln in enumerate(lines) if ln.strip() == "Attributes:")
  except StopIteration:
    return {}
  entries: dict[str, str] = {}
  current: list[str] = []
  indent = None
  pending = ""
  for ln in lines[start + 1 :]:
    if not ln.strip():
      continue
    depth = len(ln) - len(ln.lstrip())
    if indent is None:
      indent = depth
    if depth < indent:
      break
    line = (pending + " " + ln.strip()) if pending else ln.strip()
    head, colon, text = _split_entry(line)
    names = re.sub(r"\([^)]*\)", "", head)  # "a, b (0: none), c: text" documents a, b, c
    if (depth == indent or pending) and not colon and re.fullmatch(r"(\s*\w+\s*,)+\s*", names):
      pending = line  # a list of names that goes on on the next line
      continue
    was_pending, pending = bool(pending), ""
    if (
      (depth == indent or was_pending) and colon and re.fullmatch(r"\s*\w+(\s*,\s*\w+)*\s*", names)
    ):
      current = [n.strip() for n in names.split(",")]
      for n in current:
        entries[n] = text.strip()
    else:
      for n in current:
        entries[n] = (entries[n] + " " + ln.strip()).strip()
  return entries


class Key(NamedTuple):
  """One config key: its dotted name, its type, its value and its meaning."""

  name: str
  type: str
  value: Any
  meaning: str


def _first_sentence(cls) -> str:
  doc = " ".join((inspect.getdoc(cls) or "").split("\n\n")[0].split())
  return doc.split(". ")[0].rstrip(".") + "." if doc else ""


def keys(cfg, prefix: str = "") -> list[Key]:
  """Every leaf key under `cfg` (a config dataclass instance), depth first, with its meaning.

  A list of tables (``[[gaitlab.channels]]``) lists its item's keys as ``name[].key``, from
  the item class's docstring, with the current items' values.
  """
  cls = type(cfg)
  docs = attribute_docs(cls)
  hints = typing.get_type_hints(cls)
  out: list[Key] = []
  for f in dataclasses.fields(cfg):
    v = getattr(cfg, f.name)
    name = prefix + f.name
    tp = hints[f.name]
    if dataclasses.is_dataclass(v):
      out += keys(v, name + ".")
      continue
    item = typing.get_args(tp)[0] if typing.get_origin(tp) is tuple else None
    if item is not None and dataclasses.is_dataclass(item):
      item_docs = attribute_docs(item)
      item_hints = typing.get_type_hints(item)
      for g in dataclasses.fields(item):
        values = [getattr(x, g.name) for x in v]
        meaning = item_docs.get(g.name, UNDOCUMENTED)
        t = config_lib._type_name(item_hints[g.name])
        out.append(Key(f"{name}[].{g.name}", t, values, meaning))
      continue
    meaning = docs.get(f.name) or (_first_sentence(cls) if not docs else UNDOCUMENTED)
    out.append(Key(name, config_lib._type_name(tp), v, meaning))
  return out


def format_keys(cfg) -> str:
  """:func:`keys` as text: ``name = value  (type)`` and its meaning on the next line."""
  lines = []
  for k in keys(cfg):
    value = "none" if k.value is None else _scalar(k.value)
    lines.append(f"{k.name} = {value}  ({k.type})")
    lines.append(f"    {k.meaning}")
  return "\n".join(lines) + "\n"
