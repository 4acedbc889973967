"""Channel schema and demonstrations: validation and NPZ / CSV I/O.

A demonstration is one `(T_n, D)` array sampled at a fixed rate; demonstrations have
different lengths. Every column is a *channel* with a name, a group and a unit:

* ``observed``: sensors the device has (foot pressure, IMU, prosthesis joint angle),
* ``latent``: biomechanics no device measures (knee force, muscle force),
* ``control``: the prosthesis command.

Everything here is plain NumPy: it runs before anything enters ``jit`` and raises
``ValueError`` naming the problem. Loading never unpickles.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from collections.abc import Iterable, Sequence
from typing import NamedTuple

import numpy as np

GROUPS = ("observed", "latent", "control")
# An IP without a control channel predicts (filter and forecast) but commands nothing.
REQUIRED_GROUPS = ("observed", "latent")
NPZ_FORMAT = "mpipjax.demonstrations"
NPZ_VERSION = 1


class Channel(NamedTuple):
  """One signal: its name, group (observed / latent / control) and SI unit."""

  name: str
  group: str
  unit: str


@dataclasses.dataclass(frozen=True)
class Schema:
  """An ordered set of channels; "observed" and "latent" hold at least one channel each, and
  "control" may be empty (an IP for prediction alone: no controller or MPC can use it)."""

  channels: tuple[Channel, ...]

  def __post_init__(self):
    channels = tuple(Channel(*c) for c in self.channels)
    object.__setattr__(self, "channels", channels)
    if not channels:
      raise ValueError("schema: needs at least one channel, got none")
    names = [c.name for c in channels]
    seen = set()
    for c in channels:
      if not isinstance(c.name, str) or not c.name:
        raise ValueError(f"schema: channel names must be non-empty strings, got {c.name!r}")
      if c.name in seen:
        raise ValueError(f"schema: duplicate channel name {c.name!r} in {names}")
      seen.add(c.name)
      if c.group not in GROUPS:
        raise ValueError(
          f"schema: channel {c.name!r} has group {c.group!r}; expected one of {GROUPS}"
        )
      if not isinstance(c.unit, str):
        raise ValueError(f"schema: channel {c.name!r} unit must be a string, got {c.unit!r}")
    for g in REQUIRED_GROUPS:
      if not any(c.group == g for c in channels):
        raise ValueError(f"schema: group {g!r} has no channel (channels: {names})")

  @property
  def names(self) -> tuple[str, ...]:
    return tuple(c.name for c in self.channels)

  @property
  def groups(self) -> tuple[str, ...]:
    return tuple(c.group for c in self.channels)

  @property
  def units(self) -> tuple[str, ...]:
    return tuple(c.unit for c in self.channels)

  def __len__(self) -> int:
    return len(self.channels)

  def index(self, name: str) -> int:
    """Column of channel `name`; ValueError listing the valid names otherwise."""
    try:
      return self.names.index(name)
    except ValueError:
      raise ValueError(f"unknown channel {name!r}; valid channels: {list(self.names)}") from None

  def indices(self, names: Iterable[str]) -> tuple[int, ...]:
    return tuple(self.index(n) for n in names)

  def group_indices(self, group: str) -> tuple[int, ...]:
    if group not in GROUPS:
      raise ValueError(f"unknown group {group!r}; expected one of {GROUPS}")
    return tuple(i for i, c in enumerate(self.channels) if c.group == group)

  def to_json(self) -> list[list[str]]:
    return [list(c) for c in self.channels]

  @classmethod
  def from_json(cls, obj) -> Schema:
    if not isinstance(obj, list) or not all(isinstance(c, list) and len(c) == 3 for c in obj):
      raise ValueError("schema: expected a list of [name, group, unit] triples")
    return cls(tuple(Channel(*map(str, c)) for c in obj))


def _check_array(i: int, arr, width: int) -> np.ndarray:
  a = np.asarray(arr)
  if a.ndim != 2:
    raise ValueError(f"demonstration {i}: expected a (T, D) array of rank 2, got shape {a.shape}")
  if a.shape[1] != width:
    raise ValueError(
      f"demonstration {i}: expected width D={width} (one column per channel), got {a.shape[1]}"
    )
  if not np.issubdtype(a.dtype, np.number):
    raise ValueError(f"demonstration {i}: expected a numeric array, got dtype {a.dtype}")
  a = a.astype(np.float64)
  bad = ~np.isfinite(a)
  if bad.any():
    t, d = np.argwhere(bad)[0]
    raise ValueError(
      f"demonstration {i}: {int(bad.sum())} non-finite value(s) (NaN/inf), first at "
      f"sample {t}, column {d}"
    )
  return a


@dataclasses.dataclass(frozen=True)
class Demonstrations:
  """N demonstrations of one behaviour (e.g. strides), each a `(T_n, D)` array.

  Attributes:
    schema: the channels (columns), in order.
    trajectories: tuple of `(T_n, D)` float64 arrays; lengths may differ.
    sample_rate: samples per second (Hz), shared by all demonstrations.
  """

  schema: Schema
  trajectories: tuple[np.ndarray, ...]
  sample_rate: float

  def __post_init__(self):
    if not isinstance(self.schema, Schema):
      raise ValueError(f"schema: expected a Schema, got {type(self.schema).__name__}")
    if isinstance(self.trajectories, np.ndarray) and self.trajectories.ndim != 3:
      raise ValueError(
        "trajectories: expected a sequence of (T_n, D) arrays, got one array of shape "
        f"{self.trajectories.shape}"
      )
    trajs = tuple(_check_array(i, a, len(self.schema)) for i, a in enumerate(self.trajectories))
    if len(trajs) < 2:
      raise ValueError(f"trajectories: need at least 2 demonstrations, got {len(trajs)}")
    for i, a in enumerate(trajs):
      if a.shape[0] < 2:
        raise ValueError(f"demonstration {i}: needs at least 2 samples, got {a.shape[0]}")
    rate = float(self.sample_rate)
    if not np.isfinite(rate) or rate <= 0:
      raise ValueError(f"sample_rate: expected a positive number of Hz, got {self.sample_rate!r}")
    object.__setattr__(self, "trajectories", trajs)
    object.__setattr__(self, "sample_rate", rate)

  def __len__(self) -> int:
    return len(self.trajectories)

  @property
  def lengths(self) -> np.ndarray:
    return np.array([a.shape[0] for a in self.trajectories])

  def check_length(self, min_samples: int) -> None:
    """Raise if a demonstration is shorter than `min_samples` (what a basis fit needs)."""
    short = [i for i, a in enumerate(self.trajectories) if a.shape[0] < min_samples]
    if short:
      raise ValueError(
        f"demonstration {short[0]} has {self.trajectories[short[0]].shape[0]} samples; the "
        f"basis needs at least {min_samples} ({len(short)} demonstration(s) too short)"
      )

  def select(self, names: Sequence[str]) -> Demonstrations:
    """The same demonstrations restricted to the channels `names` (in that order)."""
    idx = list(self.schema.indices(names))
    schema = Schema(tuple(self.schema.channels[i] for i in idx))
    return Demonstrations(schema, tuple(a[:, idx] for a in self.trajectories), self.sample_rate)

  def channel(self, name: str) -> tuple[np.ndarray, ...]:
    j = self.schema.index(name)
    return tuple(a[:, j] for a in self.trajectories)

  # ---- NPZ -------------------------------------------------------------------------------

  def save_npz(self, path: str | os.PathLike) -> None:
    """Write one `.npz` (no pickle): a JSON header, the concatenated samples and offsets."""
    header = {
      "format": NPZ_FORMAT,
      "version": NPZ_VERSION,
      "schema": self.schema.to_json(),
      "sample_rate": self.sample_rate,
    }
    lengths = self.lengths
    np.savez(
      path,
      header=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
      samples=np.concatenate(self.trajectories, axis=0),
      lengths=lengths.astype(np.int64),
    )

  @classmethod
  def load_npz(cls, path: str | os.PathLike) -> Demonstrations:
    """Read a file of :meth:`save_npz`. Any unreadable, corrupt or inconsistent file is a
    one-line ``ValueError`` naming it."""
    try:
      with np.load(path, allow_pickle=False) as f:
        for key in ("header", "samples", "lengths"):
          if key not in f:
            raise ValueError(f"{path}: not a demonstrations file (missing array {key!r})")
        raw, samples, lengths = f["header"], f["samples"], f["lengths"]
    except ValueError:
      raise
    except Exception as e:  # noqa: BLE001  a truncated, empty or foreign file
      raise ValueError(
        f"{path}: unreadable demonstrations file ({type(e).__name__}: {e})"
      ) from None
    try:
      header = json.loads(raw.tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
      raise ValueError(f"{path}: header is not valid JSON ({e})") from None
    if not isinstance(header, dict):
      raise ValueError(f"{path}: header is not a JSON object")
    if header.get("format") != NPZ_FORMAT:
      raise ValueError(f"{path}: format {header.get('format')!r}, expected {NPZ_FORMAT!r}")
    if header.get("version") != NPZ_VERSION:
      raise ValueError(
        f"{path}: file version {header.get('version')!r}, this mpipjax reads version {NPZ_VERSION}"
      )
    for key in ("schema", "sample_rate"):
      if key not in header:
        raise ValueError(f"{path}: header has no {key!r}")
    if lengths.ndim != 1 or lengths.dtype.kind not in "iu":
      raise ValueError(
        f"{path}: lengths must be a 1-D integer array, got {lengths.dtype}{list(lengths.shape)}"
      )
    if samples.ndim != 2:
      raise ValueError(f"{path}: samples must be a (T, D) array, got shape {samples.shape}")
    if lengths.size and lengths.min() < 1:
      raise ValueError(f"{path}: lengths must be positive, got min {lengths.min()}")
    if lengths.sum() != samples.shape[0]:
      raise ValueError(
        f"{path}: lengths sum to {lengths.sum()} but there are {samples.shape[0]} samples"
      )
    splits = np.cumsum(lengths)[:-1]
    try:
      return cls(
        Schema.from_json(header["schema"]), tuple(np.split(samples, splits)), header["sample_rate"]
      )
    except ValueError as e:  # the file's contents: name the file
      raise ValueError(f"{path}: {e}") from None
    except (TypeError, KeyError, IndexError) as e:  # a malformed schema entry
      raise ValueError(f"{path}: malformed header ({type(e).__name__}: {e})") from None

  # ---- CSV -------------------------------------------------------------------------------

  def save_csv(self, directory: str | os.PathLike) -> None:
    """One `demo_XXXX.csv` per demonstration; three header rows: names, groups, units.

    The sample rate is written to `meta.json` beside them.
    """
    os.makedirs(directory, exist_ok=True)
    with open(os.path.join(directory, "meta.json"), "w") as f:
      json.dump(
        {
          "format": NPZ_FORMAT + ".csv",
          "version": NPZ_VERSION,
          "sample_rate": self.sample_rate,
          "count": len(self),
        },
        f,
      )
    for i, a in enumerate(self.trajectories):
      with open(os.path.join(directory, f"demo_{i:04d}.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(self.schema.names)
        w.writerow(self.schema.groups)
        w.writerow(self.schema.units)
        w.writerows(a.tolist())

  @classmethod
  def load_csv(cls, directory: str | os.PathLike) -> Demonstrations:
    meta_path = os.path.join(directory, "meta.json")
    if not os.path.exists(meta_path):
      raise ValueError(f"{directory}: missing meta.json (sample rate); not a demonstrations folder")
    try:
      with open(meta_path) as f:
        meta = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
      raise ValueError(f"{meta_path}: unreadable ({e})") from None
    if not isinstance(meta, dict):
      raise ValueError(f"{meta_path}: expected a JSON object")
    if "sample_rate" not in meta:
      raise ValueError(f"{meta_path}: no 'sample_rate' (Hz)")
    if meta.get("version") != NPZ_VERSION:
      raise ValueError(f"{meta_path}: version {meta.get('version')!r}, expected {NPZ_VERSION}")
    files = sorted(p for p in os.listdir(directory) if p.startswith("demo_") and p.endswith(".csv"))
    if len(files) != meta.get("count", len(files)):
      raise ValueError(f"{directory}: meta.json says {meta.get('count')} demos, found {len(files)}")
    schema, trajs = None, []
    for name in files:
      with open(os.path.join(directory, name), newline="") as f:
        rows = list(csv.reader(f))
      if len(rows) < 3:
        raise ValueError(f"{name}: expected 3 header rows (names, groups, units)")
      s = Schema(tuple(Channel(n, g, u) for n, g, u in zip(rows[0], rows[1], rows[2])))
      if schema is not None and s != schema:
        raise ValueError(f"{name}: header differs from the first file's")
      schema = s
      try:
        trajs.append(np.array(rows[3:], dtype=np.float64).reshape(-1, len(s)))
      except ValueError as e:
        raise ValueError(f"{name}: non-numeric or ragged sample rows ({e})") from None
    if schema is None:
      raise ValueError(f"{directory}: no demo_*.csv files")
    return cls(schema, tuple(trajs), meta["sample_rate"])


# ---- one demonstrations file, from a command line or a config ------------------------------

# Gait-lab files that `mpipjax import` turns into a demonstrations NPZ.
_TRIAL_SUFFIXES = (".c3d", ".mot", ".sto", ".csv")


def load_demonstrations(path: str | os.PathLike, what: str = "demonstrations") -> Demonstrations:
  """:meth:`Demonstrations.load_npz` of `path`, after checking that it is an NPZ file at all.

  A missing file, a folder or a file of another kind (a CSV, a C3D, ...) is a one-line
  ``ValueError`` naming `what` (the argument or config key), saying that a demonstrations NPZ is
  expected and how ``mpipjax import`` makes one.
  """
  p = os.fspath(path)
  make = "`mpipjax simulate` makes one, `mpipjax import` one from C3D, .mot/.sto or CSV trials"
  if os.path.isdir(p):
    raise ValueError(
      f"{what}: {p!r} is a folder; expected a demonstrations NPZ file: `mpipjax import {p} "
      "--out demos.npz` turns a folder of trials (or of demonstrations CSVs) into one"
    )
  if not os.path.isfile(p):
    raise ValueError(f"{what}: no such file {p!r}; expected a demonstrations NPZ ({make})")
  with open(p, "rb") as f:
    magic = f.read(4)
  if magic != b"PK\x03\x04":  # an NPZ is a zip archive
    ext = os.path.splitext(p)[1].lower()
    kind = f" ({ext} file)" if ext in _TRIAL_SUFFIXES else ""
    raise ValueError(
      f"{what}: {p!r} is not an NPZ file{kind}; expected a demonstrations NPZ: "
      f"`mpipjax import {p} --out demos.npz` reads gait-lab files"
    )
  return Demonstrations.load_npz(p)


# ---- derived channels ----------------------------------------------------------------------

# Channels computed from others: the summed tensions of the paper's six muscle groups on one
# side (the walker records them as ``group_<name>_<side>``).
DERIVED_PREFIX = "muscle_groups_"


def _derived_columns(names: Sequence[str], channel: str) -> list[int] | None:
  """The columns summed into a derived `channel`, or None if it is not a derived name."""
  if not channel.startswith(DERIVED_PREFIX):
    return None
  side = channel[len(DERIVED_PREFIX) :]
  return [i for i, n in enumerate(names) if n.startswith("group_") and n.endswith(f"_{side}")]


def with_derived_channels(names: Sequence[str], values: np.ndarray):
  """``(names, values)`` of recorded channels (last axis) plus ``muscle_groups_{r,l}``."""
  names = list(names)
  cols = [values]
  for side in "rl":
    idx = _derived_columns(names, f"{DERIVED_PREFIX}{side}")
    cols.append(values[..., idx].sum(-1, keepdims=True))
  return tuple(names) + tuple(f"{DERIVED_PREFIX}{s}" for s in "rl"), np.concatenate(cols, -1)


def select_channels(
  demos: Demonstrations, channels: Sequence[str], what: str = "ip.channels"
) -> Demonstrations:
  """`demos` restricted to `channels`, in that order (all of them when empty), deriving
  ``muscle_groups_{r,l}`` from the ``group_*`` channels where the file lacks them.

  Raises:
    ValueError: a channel neither in the demonstrations nor derivable (named with `what`).
  """
  if not channels:
    return demos
  names = list(demos.schema.names)
  cols: list[Channel] = []
  sources: list[int | list[int]] = []  # a column, or the columns summed into a derived one
  for c in channels:
    if c in names:
      cols.append(demos.schema.channels[names.index(c)])
      sources.append(names.index(c))
      continue
    idx = _derived_columns(names, c)
    if idx is None or not idx:
      need = f" ({c!r} needs group_*_{c[-1]} channels)" if idx is not None else ""
      raise ValueError(
        f"{what}: unknown channel {c!r}{need}; valid: "
        f"{names + [DERIVED_PREFIX + 'r', DERIVED_PREFIX + 'l']}"
      )
    cols.append(Channel(c, "latent", "N"))
    sources.append(idx)
  trajs = tuple(
    np.stack([a[:, s].sum(1) if isinstance(s, list) else a[:, s] for s in sources], 1)
    for a in demos.trajectories
  )
  return Demonstrations(Schema(tuple(cols)), trajs, demos.sample_rate)
