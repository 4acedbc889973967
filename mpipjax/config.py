"""Experiment configs: `configs/*.toml` mapped onto frozen dataclasses.

A TOML file holds nested tables (``[fit.basis]``, ``[filter]``, ``[mpc]``, ...) that map onto
nested frozen dataclasses; ``--set key.sub=value`` overrides are parsed to the field's type.
Unknown keys and wrong types raise ``ValueError`` naming the key and listing the valid ones.
Every missing key takes the dataclass default, so a config file only says what differs.

    cfg = load("configs/tiny.toml", overrides=["fit.basis.n_basis=6", "filter.update=sqrt"])
    save_resolved(cfg, "runs/tiny/config.json")   # what actually ran, next to the results

The resolved config is JSON (TOML has no null); `load` reads it back like a TOML file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tomllib
import types
import typing
from collections.abc import Sequence
from typing import Any, Literal

from mpipjax import mpc as _mpc
from mpipjax.basis import BasisConfig  # noqa: F401  (re-exported section type)
from mpipjax.enkf import FilterConfig
from mpipjax.primitives import FitConfig

# Cost terms of `mpipjax.costs` (kept literal here so reading a config needs no JAX import).
COST_TERMS = (
  "knee_force_reduction",
  "muscle_force_reduction",
  "knee_force_increase",
  "ankle_symmetry",
  "control_change",
)


def _positive(obj, *names):
  for n in names:
    v = getattr(obj, n)
    if v <= 0:
      raise ValueError(f"{n}: expected a positive value, got {v!r}")


def _nonnegative(obj, *names):
  for n in names:
    v = getattr(obj, n)
    if not v >= 0:
      raise ValueError(f"{n}: expected a value >= 0, got {v!r}")


# ---- sections --------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SimConfig:
  """Where demonstrations come from (`mpipjax simulate`).

  Attributes:
    backend: "synthetic" (`mpipjax.synthetic.cyclic_demos`) or "mujoco" (`mpipjax.sim.demos`).
    n_demos: number of demonstrations (strides).
    seed: random seed of the demonstrations.
    mean_length: mean stride length in samples (synthetic).
    offset: half-range of the random control offsets of the training prosthesis (rad for the
      walker: its per-stride random offset).
    noise: sensor noise relative to each channel's peak (synthetic).
    walker: committed reflex-walker set (mujoco; ``mpipjax/data/walker_<name>.json``).
    walkers: walkers in parallel (mujoco).
    duration: simulated seconds per walker (mujoco).
    quasi_passive: amplitude of the training prosthesis' push-off offset curve, rad (mujoco).
  """

  backend: Literal["synthetic", "mujoco"] = "synthetic"
  n_demos: int = 20
  seed: int = 0
  mean_length: int = 100
  offset: float = 0.05
  noise: float = 0.01
  walker: str = "amputee"
  walkers: int = 8
  duration: float = 30.0
  quasi_passive: float = 0.1

  def __post_init__(self):
    _positive(self, "n_demos", "mean_length", "walkers", "duration")
    _nonnegative(self, "offset", "noise", "quasi_passive")


@dataclasses.dataclass(frozen=True)
class DataConfig:
  """Which demonstration channels `mpipjax train` fits.

  Attributes:
    channels: channel names to keep, in this order (empty: every channel of the file). Names
      the file lacks but `mpipjax.table1.ip_demonstrations` derives (``muscle_groups_r``) are
      derived.
  """

  channels: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class FilterSection:
  """Filter settings: the static `enkf.FilterConfig` plus the traced `enkf.FilterParams` scalars.

  Attributes:
    ensemble_size, init, update: see `enkf.FilterConfig`.
    noise_scale, initial_phase_mean, initial_phase_std, phase_velocity_std_scale, wrap_pull:
      see `enkf.FilterParams`.
    phase_process_noise: `q` of the predict step; 0 makes the predict deterministic, which the
      device runtime requires (it never samples).
    seed: PRNG seed of the initial ensemble.
  """

  ensemble_size: int | None = None
  init: Literal["demos", "prior"] = "demos"
  update: Literal["stochastic", "sqrt"] = "sqrt"
  noise_scale: float = 1.0
  phase_process_noise: float = 0.0
  initial_phase_mean: float = 0.0
  initial_phase_std: float = 0.0
  phase_velocity_std_scale: float = 1.0
  wrap_pull: float = 0.25
  seed: int = 0

  def __post_init__(self):
    self.filter_config()  # validates ensemble_size / init / update
    _nonnegative(
      self, "noise_scale", "phase_process_noise", "initial_phase_std", "phase_velocity_std_scale"
    )
    if not 0.0 <= self.wrap_pull <= 1.0:
      raise ValueError(f"wrap_pull: expected a number in [0, 1], got {self.wrap_pull!r}")

  def filter_config(self) -> FilterConfig:
    return FilterConfig(ensemble_size=self.ensemble_size, init=self.init, update=self.update)

  def param_overrides(self) -> dict[str, float]:
    """Keyword overrides for `enkf.default_params`."""
    return dict(
      noise_scale=self.noise_scale,
      phase_process_noise=self.phase_process_noise,
      initial_phase_mean=self.initial_phase_mean,
      initial_phase_std=self.initial_phase_std,
      phase_velocity_std_scale=self.phase_velocity_std_scale,
      wrap_pull=self.wrap_pull,
    )


@dataclasses.dataclass(frozen=True)
class CostWeights:
  """Weights `alpha_l` of the built-in cost terms (`mpipjax.costs`); 0 switches a term off.

  Defaults are ``mpc.DEFAULT_COST``: knee-force reduction with a small control-change penalty.
  """

  knee_force_reduction: float = 1.0
  muscle_force_reduction: float = 0.0
  knee_force_increase: float = 0.0
  ankle_symmetry: float = 0.0
  control_change: float = 0.1

  def as_dict(self) -> dict[str, float]:
    """The non-zero weights (a zero-weight term needs no channels)."""
    return {k: v for k, v in to_dict(self).items() if v != 0.0}


@dataclasses.dataclass(frozen=True)
class CostSection:
  """The MPC cost: term weights (``[cost.weights]``) and the channels each term uses.

  Attributes:
    weights: term weights.
    knee_channels, muscle_channels, prosthesis_ankle, intact_ankle, control, symmetry_shift:
      see `costs.CostConfig`.
  """

  weights: CostWeights = CostWeights()
  knee_channels: tuple[str, ...] = ("knee_force",)
  muscle_channels: tuple[str, ...] = ("muscle_force",)
  prosthesis_ankle: str | None = "ankle_angle"
  intact_ankle: str | None = None
  control: tuple[str, ...] = ("ankle_offset",)
  symmetry_shift: float = 0.5

  def cost_config(self):
    from mpipjax import costs

    return costs.CostConfig(
      knee_channels=self.knee_channels,
      muscle_channels=self.muscle_channels,
      prosthesis_ankle=self.prosthesis_ankle,
      intact_ankle=self.intact_ankle,
      control=self.control,
      symmetry_shift=self.symmetry_shift,
    )


@dataclasses.dataclass(frozen=True)
class MPCSection:
  """MPC settings: the static `mpc.MPCConfig` fields and the traced `mpc.MPCParams` scalars.

  Attributes:
    prediction, n_candidates, iterations, optimizer, quadrature_order, quadrature_panels,
      grid_size, unroll: see `mpc.MPCConfig` (its cost comes from ``[cost]``).
    signal_horizon, control_horizon, learning_rate, final_learning_rate, shrinkage, ridge,
      prior_blend: see `mpc.MPCParams` (cost weights from ``[cost.weights]``, term scales
      from the model).
  """

  # Defaults come from the library (one copy): mpc.MPCConfig's fields, mpc.PARAM_DEFAULTS.
  prediction: Literal["conditional", "paper"] = _mpc.MPCConfig.prediction
  n_candidates: int = _mpc.MPCConfig.n_candidates
  iterations: int = _mpc.MPCConfig.iterations
  optimizer: str = _mpc.MPCConfig.optimizer
  quadrature_order: int = _mpc.MPCConfig.quadrature_order
  quadrature_panels: int = _mpc.MPCConfig.quadrature_panels
  grid_size: int = _mpc.MPCConfig.grid_size
  unroll: int = _mpc.MPCConfig.unroll
  signal_horizon: float = _mpc.PARAM_DEFAULTS["signal_horizon"]
  control_horizon: float = _mpc.PARAM_DEFAULTS["control_horizon"]
  learning_rate: float = _mpc.PARAM_DEFAULTS["learning_rate"]
  final_learning_rate: float = _mpc.PARAM_DEFAULTS["final_learning_rate"]
  shrinkage: float = _mpc.PARAM_DEFAULTS["shrinkage"]
  ridge: float = _mpc.PARAM_DEFAULTS["ridge"]
  prior_blend: float = _mpc.PARAM_DEFAULTS["prior_blend"]

  _PARAMS = (
    "signal_horizon",
    "control_horizon",
    "learning_rate",
    "final_learning_rate",
    "shrinkage",
    "ridge",
    "prior_blend",
  )

  def mpc_config(self, cost: CostSection):
    static = {k: v for k, v in to_dict(self).items() if k not in self._PARAMS}
    return _mpc.MPCConfig(cost=cost.cost_config(), **static)

  def param_overrides(self) -> dict[str, float]:
    """Keyword overrides for `mpc.default_params`."""
    return {k: getattr(self, k) for k in self._PARAMS}


@dataclasses.dataclass(frozen=True)
class EvalConfig:
  """Held-out evaluation (`mpipjax evaluate`).

  Attributes:
    mode: "stream" (open loop on a held-out synthetic walk) or "closed_loop" (the simulated
      closed-loop evaluation).
    n_cycles: strides of the held-out stream.
    seed: seed of the held-out stream (differs from the training seed by default).
    length: samples per stride of the stream.
    offset: control offset of the stream's human.
    noise: sensor noise of the stream.
    dropout: probability that an observed channel is missing at a tick.
    nan_rate: probability that an observed value is NaN at a tick (a sensor glitch).
    observed: channels the device reads; empty means the model's "observed" group.
    walker: closed loop: the committed reflex-walker set (``mpipjax/data/walker_<name>.json``).
    walkers: closed loop: walkers in parallel (perturbed starts from ``seed``).
    duration: closed loop: simulated seconds per walker.
    prosthesis_every: closed loop: a prosthesis tick every this many walker steps (10 ms).
  """

  mode: Literal["stream", "closed_loop"] = "stream"
  n_cycles: int = 5
  seed: int = 101
  length: int = 100
  offset: float = 0.0
  noise: float = 0.01
  dropout: float = 0.0
  nan_rate: float = 0.0
  observed: tuple[str, ...] = ()
  walker: str = "amputee"
  walkers: int = 4
  duration: float = 10.0
  prosthesis_every: int = 2

  def __post_init__(self):
    _positive(self, "n_cycles", "length", "walkers", "duration", "prosthesis_every")
    _nonnegative(self, "noise")
    for name in ("dropout", "nan_rate"):
      v = getattr(self, name)
      if not 0.0 <= v <= 1.0:
        raise ValueError(f"eval.{name}: expected a probability in [0, 1], got {v!r}")


@dataclasses.dataclass(frozen=True)
class ExportConfig:
  """`mpipjax export`: the frozen controller for the device (`export.freeze`).

  Attributes:
    observed: channels the device reads (`step(obs)` takes them in this order); empty means
      the model's "observed" group.
    control_rate: control ticks per second on the device; `None` is the demonstrations' rate.
    sensor_gate: values further than this many trained ranges outside the trained range are
      treated as unobserved.
    command_margin: the command range is the trained range widened by this fraction of it.
    observe_command: feed the previous command to the filter as the control channel's
      observation (as ``controllers.ControllerConfig.observe_command``).
  """

  observed: tuple[str, ...] = ()
  control_rate: float | None = None
  sensor_gate: float = 5.0
  command_margin: float = 0.0
  observe_command: bool = False

  def __post_init__(self):
    if self.control_rate is not None and not self.control_rate > 0:
      raise ValueError(f"control_rate: expected a positive number of Hz, got {self.control_rate!r}")
    if not self.sensor_gate > 0:
      raise ValueError(f"sensor_gate: expected a positive number, got {self.sensor_gate!r}")
    _nonnegative(self, "command_margin")


@dataclasses.dataclass(frozen=True)
class Config:
  """One experiment's settings (the root of a `configs/*.toml` file).

  Attributes:
    name: run name (results go to `out_dir/name` unless a command says otherwise).
    out_dir: root directory of results.
    seed: global seed.
    x64: run JAX in float64 (the device runtime always computes in float64).
    sim: demonstrations.
    data: which demonstration channels are fitted.
    fit: IP fit (with `[fit.basis]`).
    filter: EnBIP filter.
    mpc: model-predictive control (see `mpipjax.mpc`).
    cost: cost weights (see `mpipjax.costs`).
    eval: held-out evaluation.
    export: frozen controller.
  """

  name: str = "default"
  out_dir: str = "runs"
  seed: int = 0
  x64: bool = True
  sim: SimConfig = SimConfig()
  data: DataConfig = DataConfig()
  fit: FitConfig = FitConfig()
  filter: FilterSection = FilterSection()
  mpc: MPCSection = MPCSection()
  cost: CostSection = CostSection()
  eval: EvalConfig = EvalConfig()
  export: ExportConfig = ExportConfig()


# ---- generic mapping -------------------------------------------------------------------------


def _hints(cls) -> dict[str, Any]:
  return typing.get_type_hints(cls)


def _type_name(tp) -> str:
  origin = typing.get_origin(tp)
  if origin is Literal:
    return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
  if origin in (typing.Union, types.UnionType):
    return " or ".join(_type_name(a) for a in typing.get_args(tp))
  if origin is tuple:
    args = typing.get_args(tp)
    return f"list of {_type_name(args[0])}" if args else "list"
  if tp is type(None):
    return "none"
  if dataclasses.is_dataclass(tp):
    return f"table [{tp.__name__}]"
  return getattr(tp, "__name__", str(tp))


def _coerce(value, tp, key: str):
  """`value` (from TOML/JSON) as type `tp`, or a ValueError naming `key`."""
  origin = typing.get_origin(tp)
  if dataclasses.is_dataclass(tp):
    if not isinstance(value, dict):
      raise ValueError(f"{key}: expected a table ({_type_name(tp)}), got {value!r}")
    return from_dict(tp, value, prefix=key)
  if origin in (typing.Union, types.UnionType):
    args = typing.get_args(tp)
    if value is None and type(None) in args:
      return None
    errors = []
    for a in args:
      if a is type(None):
        continue
      try:
        return _coerce(value, a, key)
      except ValueError as e:
        errors.append(str(e))
    raise ValueError(f"{key}: expected {_type_name(tp)}, got {value!r}")
  if origin is Literal:
    if value in typing.get_args(tp) and type(value) in {type(a) for a in typing.get_args(tp)}:
      return value
    raise ValueError(f"{key}: expected {_type_name(tp)}, got {value!r}")
  if origin is tuple:
    if not isinstance(value, (list, tuple)):
      raise ValueError(f"{key}: expected {_type_name(tp)}, got {value!r}")
    args = typing.get_args(tp)
    item = args[0] if args else Any
    return tuple(_coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value))
  if tp is Any:
    return value
  if tp is bool:
    if isinstance(value, bool):
      return value
  elif tp is int:
    if isinstance(value, int) and not isinstance(value, bool):
      return value
  elif tp is float:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
      return float(value)
  elif tp is str:
    if isinstance(value, str):
      return value
  elif tp is type(None):
    if value is None:
      return None
  else:
    raise ValueError(f"{key}: unsupported config type {tp!r}")
  raise ValueError(f"{key}: expected {_type_name(tp)}, got {value!r} ({type(value).__name__})")


def from_dict(cls, data: dict, prefix: str = ""):
  """Build the frozen dataclass `cls` from a nested dict; missing keys take the defaults.

  Raises:
    ValueError: an unknown key (the message lists the valid keys), a value of the wrong type, or
      a value the dataclass itself rejects (prefixed with the section).
  """
  if not isinstance(data, dict):
    raise ValueError(f"{prefix or 'config'}: expected a table, got {data!r}")
  hints = _hints(cls)
  fields = [f.name for f in dataclasses.fields(cls)]
  kwargs = {}
  for k, v in data.items():
    key = f"{prefix}.{k}" if prefix else k
    if k not in fields:
      raise ValueError(
        f"unknown config key {key!r}; valid keys"
        f"{' in [' + prefix + ']' if prefix else ''}: {fields}"
      )
    kwargs[k] = _coerce(v, hints[k], key)
  try:
    return cls(**kwargs)
  except ValueError as e:
    raise ValueError(f"{prefix}: {e}" if prefix else str(e)) from None


def to_dict(cfg) -> dict:
  """A config dataclass as a nested JSON-able dict (tuples become lists)."""
  out = {}
  for f in dataclasses.fields(cfg):
    v = getattr(cfg, f.name)
    if dataclasses.is_dataclass(v):
      v = to_dict(v)
    elif isinstance(v, tuple):
      v = list(v)
    out[f.name] = v
  return out


def parse_override(text: str) -> tuple[list[str], Any]:
  """`"fit.basis.n_basis=12"` -> `(["fit", "basis", "n_basis"], 12)`.

  The value is read as a TOML value when it is one (numbers, booleans, quoted strings, lists);
  otherwise it is a bare string; `none`/`null` is None.
  """
  if "=" not in text:
    raise ValueError(f"--set {text!r}: expected key.sub=value")
  key, raw = text.split("=", 1)
  key, raw = key.strip(), raw.strip()
  if not key or any(not part for part in key.split(".")):
    raise ValueError(f"--set {text!r}: empty key")
  if raw.lower() in ("none", "null"):
    return key.split("."), None
  try:
    value = tomllib.loads(f"v = {raw}")["v"]
  except tomllib.TOMLDecodeError:
    value = raw
  return key.split("."), value


def _apply(data: dict, path: list[str], value, cls) -> None:
  """Set `data[path] = value` after checking that every part of `path` names a field."""
  node, tp = data, cls
  for i, part in enumerate(path):
    key = ".".join(path[: i + 1])
    if not dataclasses.is_dataclass(tp):
      raise ValueError(f"--set {'.'.join(path)}: {'.'.join(path[:i])!r} is not a table")
    fields = [f.name for f in dataclasses.fields(tp)]
    if part not in fields:
      section = ".".join(path[:i])
      raise ValueError(
        f"unknown config key {key!r}; valid keys"
        f"{' in [' + section + ']' if section else ''}: {fields}"
      )
    tp = _hints(tp)[part]
    if i == len(path) - 1:
      if dataclasses.is_dataclass(tp):
        raise ValueError(
          f"--set {key}: is a table; set one of its keys {[f.name for f in dataclasses.fields(tp)]}"
        )
      node[part] = value
    else:
      node = node.setdefault(part, {})
      if not isinstance(node, dict):
        raise ValueError(f"{key}: expected a table")


def load(path: str | os.PathLike | None = None, overrides: Sequence[str] = (), cls=Config):
  """Read a TOML (or resolved JSON) config, apply `--set` overrides, build `cls`.

  Args:
    path: `configs/*.toml` or a resolved `config.json`; `None` uses only defaults.
    overrides: `"key.sub=value"` strings, applied in order after the file.
    cls: the root dataclass.
  """
  data: dict = {}
  if path is not None:
    path = os.fspath(path)
    if not os.path.isfile(path):
      raise ValueError(f"config: no such file {path!r}")
    with open(path, "rb") as f:
      raw = f.read()
    try:
      data = json.loads(raw) if path.endswith(".json") else tomllib.loads(raw.decode())
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as e:
      raise ValueError(
        f"config {path!r}: not valid {'JSON' if path.endswith('.json') else 'TOML'} ({e})"
      ) from None
  for text in overrides:
    keys, value = parse_override(text)
    _apply(data, keys, value, cls)
  return from_dict(cls, data)


def save_resolved(cfg, path: str | os.PathLike) -> str:
  """Write the resolved config as JSON (readable by `load`). Returns the path."""
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, "w") as f:
    json.dump(to_dict(cfg), f, indent=2, sort_keys=False)
    f.write("\n")
  return os.fspath(path)
