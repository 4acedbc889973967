"""Checkpoints through orbax-checkpoint: trained models and resumable sweep state.

Every use of orbax in mpipjax goes through this module, so a move to orbax's v1 API touches one
file. A checkpoint directory holds numbered steps (``CheckpointManager``); each step has two
items:

* ``model`` (or ``state``): the arrays, written with ``StandardSave``;
* ``meta``: JSON (``JsonSave``) with a format tag, the schema version, everything static (the
  channel layout, the basis kind, array shapes and dtypes), the resolved config and the
  training metadata.

Loading checks the format, the schema version, the items, the array names, shapes and dtypes
against the JSON, and (optionally) the channels the caller expects; any mismatch is a
``ValueError`` that says what is wrong. Nothing is unpickled.
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import os
import platform
from collections.abc import Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import basis as basis_lib
from mpipjax.primitives import ChannelLayout, IPModel

MODEL_FORMAT = "mpipjax.ipmodel"
STATE_FORMAT = "mpipjax.state"
SCHEMA_VERSION = 1

# IPModel array fields in the order they are stored (basis arrays are prefixed "basis_").
_MODEL_ARRAYS = tuple(f for f in IPModel._fields if f not in ("basis", "layout"))


class ModelCheckpoint(NamedTuple):
  """What `load_model` returns.

  Attributes:
    model: the restored `IPModel`.
    config: the resolved config saved with it (a JSON dict; empty if none was saved).
    metadata: training metadata (user entries plus ``created``, library versions).
    step: the checkpoint step that was read.
  """

  model: IPModel
  config: dict
  metadata: dict
  step: int


class StateCheckpoint(NamedTuple):
  """What `restore_state` returns: the pytree, its JSON metadata and the step."""

  state: Any
  metadata: dict
  step: int


# ---- helpers ---------------------------------------------------------------------------------


def _jsonable(obj):
  """Dataclasses, NamedTuples, tuples and NumPy scalars/arrays as plain JSON values."""
  if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
    return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
  if isinstance(obj, tuple) and hasattr(obj, "_fields"):
    return {k: _jsonable(v) for k, v in zip(obj._fields, obj)}
  if isinstance(obj, Mapping):
    return {str(k): _jsonable(v) for k, v in obj.items()}
  if isinstance(obj, (list, tuple)):
    return [_jsonable(v) for v in obj]
  if isinstance(obj, (np.ndarray, jax.Array)):
    return np.asarray(obj).tolist()
  if isinstance(obj, np.generic):
    return obj.item()
  if obj is None or isinstance(obj, (bool, int, float, str)):
    return obj
  raise ValueError(f"cannot store a {type(obj).__name__} as JSON metadata: {obj!r}")


def _version(dist: str) -> str:
  try:
    return importlib.metadata.version(dist)
  except importlib.metadata.PackageNotFoundError:
    return "unknown"


def _versions() -> dict:
  return {
    "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    "mpipjax": _version("mpipjax"),
    "jax": jax.__version__,
    "numpy": np.__version__,
    "orbax_checkpoint": _version("orbax-checkpoint"),
    "python": platform.python_version(),
  }


def _manager(directory, item_names, *, read_only: bool, max_to_keep: int | None = None):
  import orbax.checkpoint as ocp

  # Readers pass create=False (orbax's read_only mode only adds log noise; nothing is written
  # by a manager that never saves).
  options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=not read_only)
  return ocp.CheckpointManager(
    os.path.abspath(os.fspath(directory)), options=options, item_names=item_names
  )


def _pick_step(directory, mgr, step):
  steps = sorted(mgr.all_steps())
  if not steps:
    tmp = [p for p in os.listdir(directory) if "tmp" in p]
    hint = f" (unfinished writes: {tmp}; the save was interrupted)" if tmp else ""
    raise ValueError(f"checkpoint {os.fspath(directory)!r}: no finished checkpoint step{hint}")
  if step is None:
    return steps[-1]
  if step not in steps:
    raise ValueError(
      f"checkpoint {os.fspath(directory)!r}: no step {step}; available steps: {steps}"
    )
  return int(step)


def _check_dir(directory):
  if directory is None or not os.fspath(directory):
    raise ValueError("directory: expected a checkpoint directory, got an empty path")
  if not os.path.isdir(directory):
    raise ValueError(f"checkpoint {os.fspath(directory)!r}: no such directory")


def _check_items(directory, step, names):
  """Orbax reports a missing item deep inside; name it here instead."""
  for name in names:
    path = os.path.join(os.fspath(directory), str(step), name)
    if not os.path.isdir(path):
      raise ValueError(
        f"checkpoint {os.fspath(directory)!r} step {step}: missing item {name!r} "
        f"(partial or foreign checkpoint)"
      )


def _restore_meta(directory, mgr, step, fmt):
  import orbax.checkpoint as ocp

  try:
    meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
  except Exception as e:  # orbax raises a variety of types for unreadable files
    raise ValueError(
      f"checkpoint {os.fspath(directory)!r} step {step}: cannot read item "
      f"'meta' ({type(e).__name__}: {e})"
    ) from None
  if not isinstance(meta, dict):
    raise ValueError(
      f"checkpoint {os.fspath(directory)!r} step {step}: 'meta' is not a JSON object"
    )
  if meta.get("format") != fmt:
    raise ValueError(
      f"checkpoint {os.fspath(directory)!r}: format {meta.get('format')!r}, expected {fmt!r}"
    )
  if meta.get("schema_version") != SCHEMA_VERSION:
    raise ValueError(
      f"checkpoint {os.fspath(directory)!r}: schema version "
      f"{meta.get('schema_version')!r}, this mpipjax reads version "
      f"{SCHEMA_VERSION}"
    )
  return meta


def _restore_arrays(directory, mgr, step, item, specs: dict):
  """Restore a flat dict of NumPy arrays whose shapes/dtypes the JSON `specs` describe."""
  import orbax.checkpoint as ocp

  target = {k: np.zeros(tuple(s["shape"]), np.dtype(s["dtype"])) for k, s in specs.items()}
  try:
    out = mgr.restore(step, args=ocp.args.Composite(**{item: ocp.args.StandardRestore(target)}))[
      item
    ]
  except Exception as e:
    raise ValueError(
      f"checkpoint {os.fspath(directory)!r} step {step}: cannot read item "
      f"{item!r}, which does not match its metadata ({type(e).__name__}: "
      f"{str(e)[:300]})"
    ) from None
  for k, s in specs.items():
    a = np.asarray(out.get(k)) if k in out else None
    if a is None or a.shape != tuple(s["shape"]) or a.dtype != np.dtype(s["dtype"]):
      got = None if a is None else (a.shape, str(a.dtype))
      raise ValueError(
        f"checkpoint {os.fspath(directory)!r} step {step}: array {k!r} is "
        f"{got}, metadata says {(tuple(s['shape']), s['dtype'])}"
      )
  return {k: np.asarray(out[k]) for k in specs}


def _specs(arrays: Mapping[str, np.ndarray]) -> dict:
  return {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in arrays.items()}


# ---- models ----------------------------------------------------------------------------------


def model_arrays(model: IPModel) -> dict[str, np.ndarray]:
  """The arrays of an `IPModel` as a flat dict of NumPy arrays (what the checkpoint stores)."""
  out = {
    "basis_centers": np.asarray(model.basis.centers),
    "basis_width": np.asarray(model.basis.width),
  }
  out.update({f: np.asarray(getattr(model, f)) for f in _MODEL_ARRAYS})
  return out


def model_from_arrays(
  layout: ChannelLayout, basis_kind: str, arrays: Mapping[str, np.ndarray], dtype=None
) -> IPModel:
  """Rebuild an `IPModel` from `model_arrays` output, checking shapes against `layout`.

  Args:
    layout: the static channel layout.
    basis_kind: one of `basis.KINDS`.
    arrays: the flat dict of `model_arrays`.
    dtype: float dtype of the JAX arrays; `None` is JAX's default float (what `fit` produces).
  """
  if basis_kind not in basis_lib.KINDS:
    raise ValueError(f"basis_kind: expected one of {basis_lib.KINDS}, got {basis_kind!r}")
  missing = [k for k in ("basis_centers", "basis_width") + _MODEL_ARRAYS if k not in arrays]
  if missing:
    raise ValueError(f"arrays: missing {missing}")
  d, b, w = layout.n_channels, layout.n_basis, layout.n_weights
  n = np.shape(arrays["demo_weights"])[0] if np.ndim(arrays["demo_weights"]) == 2 else -1
  expected = {
    "basis_centers": (b,),
    "basis_width": (),
    "weight_mean": (w,),
    "weight_cov": (w, w),
    "demo_weights": (n, w),
    "phase_velocity_mean": (),
    "phase_velocity_var": (),
    "observation_noise": (d,),
    "weight_lo": (w,),
    "weight_hi": (w,),
    "reconstruction_rmse": (d,),
  }
  for k, shape in expected.items():
    if tuple(np.shape(arrays[k])) != shape:
      raise ValueError(
        f"arrays: {k!r} has shape {tuple(np.shape(arrays[k]))}, the layout "
        f"({d} channels x {b} basis functions) needs {shape}"
      )
  dtype = dtype or jnp.asarray(0.0).dtype
  f = lambda x: jnp.asarray(np.asarray(x), dtype)
  basis = basis_lib.Basis(f(arrays["basis_centers"]), f(arrays["basis_width"]), basis_kind)
  return IPModel(basis=basis, layout=layout, **{k: f(arrays[k]) for k in _MODEL_ARRAYS})


def layout_to_json(layout: ChannelLayout) -> dict:
  return {
    "names": list(layout.names),
    "groups": list(layout.groups),
    "units": list(layout.units),
    "n_basis": int(layout.n_basis),
    "sample_rate": float(layout.sample_rate),
    "cyclic": bool(layout.cyclic),
  }


def layout_from_json(obj) -> ChannelLayout:
  try:
    layout = ChannelLayout(
      tuple(obj["names"]),
      tuple(obj["groups"]),
      tuple(obj["units"]),
      int(obj["n_basis"]),
      float(obj["sample_rate"]),
      bool(obj["cyclic"]),
    )
  except (KeyError, TypeError) as e:
    raise ValueError(f"layout: malformed channel layout in metadata ({e!r})") from None
  if not (len(layout.names) == len(layout.groups) == len(layout.units)):
    raise ValueError(
      f"layout: {len(layout.names)} names, {len(layout.groups)} groups and "
      f"{len(layout.units)} units; they must match"
    )
  return layout


def save_model(
  directory,
  model: IPModel,
  *,
  config=None,
  metadata: Mapping | None = None,
  step: int = 0,
  overwrite: bool = False,
) -> str:
  """Write a trained model, its resolved config and training metadata as checkpoint `step`.

  Args:
    directory: checkpoint directory (created if needed).
    model: the fitted `IPModel`.
    config: the resolved config (a dataclass or a JSON-able dict), stored as JSON.
    metadata: training metadata (JSON-able); creation time and library versions are added.
    step: checkpoint step number.
    overwrite: replace an existing step instead of raising.

  Returns:
    The absolute path of the step directory.
  """
  import orbax.checkpoint as ocp

  if not isinstance(model, IPModel):
    raise ValueError(f"model: expected an IPModel, got {type(model).__name__}")
  arrays = model_arrays(model)
  meta = {
    "format": MODEL_FORMAT,
    "schema_version": SCHEMA_VERSION,
    "layout": layout_to_json(model.layout),
    "basis_kind": model.basis.kind,
    "arrays": _specs(arrays),
    "config": _jsonable(config) if config is not None else {},
    "metadata": {**_versions(), **_jsonable(dict(metadata or {}))},
  }
  mgr = _manager(directory, ("model", "meta"), read_only=False)
  try:
    if step in mgr.all_steps():
      if not overwrite:
        raise ValueError(
          f"checkpoint {os.fspath(directory)!r} already has step {step}; pass "
          f"overwrite=True or another step"
        )
      mgr.delete(step)
    mgr.save(
      step,
      args=ocp.args.Composite(model=ocp.args.StandardSave(arrays), meta=ocp.args.JsonSave(meta)),
      force=True,
    )
    mgr.wait_until_finished()
  finally:
    mgr.close()
  return os.path.join(os.path.abspath(os.fspath(directory)), str(step))


def load_model(
  directory, *, step: int | None = None, expected_channels=None, dtype=None
) -> ModelCheckpoint:
  """Restore a model written by `save_model`.

  Args:
    directory: checkpoint directory.
    step: which step; `None` is the latest.
    expected_channels: optional sequence of channel names the caller needs, in order.
    dtype: float dtype of the restored arrays; `None` is JAX's default float.

  Returns:
    A `ModelCheckpoint(model, config, metadata, step)`.

  Raises:
    ValueError: missing directory or step, partial checkpoint, wrong format or schema version,
      arrays that disagree with the metadata, or channels that differ from `expected_channels`.
  """
  _check_dir(directory)
  mgr = _manager(directory, ("model", "meta"), read_only=True)
  try:
    step = _pick_step(directory, mgr, step)
    _check_items(directory, step, ("meta",))
    meta = _restore_meta(directory, mgr, step, MODEL_FORMAT)
    _check_items(directory, step, ("model",))
    for key in ("layout", "basis_kind", "arrays"):
      if key not in meta:
        raise ValueError(f"checkpoint {os.fspath(directory)!r}: metadata lacks {key!r}")
    layout = layout_from_json(meta["layout"])
    if expected_channels is not None and tuple(expected_channels) != layout.names:
      raise ValueError(
        f"checkpoint {os.fspath(directory)!r}: channels {list(layout.names)} "
        f"differ from the expected {list(expected_channels)}"
      )
    specs = meta["arrays"]
    missing = sorted(set(("basis_centers", "basis_width") + _MODEL_ARRAYS) - set(specs))
    if missing:
      raise ValueError(f"checkpoint {os.fspath(directory)!r}: metadata lists no arrays {missing}")
    arrays = _restore_arrays(directory, mgr, step, "model", specs)
  finally:
    mgr.close()
  try:
    model = model_from_arrays(layout, meta["basis_kind"], arrays, dtype)
  except ValueError as e:
    raise ValueError(f"checkpoint {os.fspath(directory)!r}: {e}") from None
  return ModelCheckpoint(model, meta.get("config", {}), meta.get("metadata", {}), step)


# ---- sweep state -----------------------------------------------------------------------------


def save_state(
  directory, step: int, state, metadata: Mapping | None = None, *, max_to_keep: int | None = 2
) -> None:
  """Save a pytree of arrays (optimiser / CMA-ES / sweep state) and JSON metadata at `step`.

  Keeps the newest `max_to_keep` steps (`None` keeps all). The tree structure and leaf shapes
  are recorded so `restore_state` can refuse a state of another shape.
  """
  import orbax.checkpoint as ocp

  leaves, treedef = jax.tree_util.tree_flatten(state)
  meta = {
    "format": STATE_FORMAT,
    "schema_version": SCHEMA_VERSION,
    "treedef": str(treedef),
    "leaves": [{"shape": list(np.shape(x)), "dtype": str(np.asarray(x).dtype)} for x in leaves],
    "metadata": {**_versions(), **_jsonable(dict(metadata or {}))},
  }
  mgr = _manager(directory, ("state", "meta"), read_only=False, max_to_keep=max_to_keep)
  try:
    if step in mgr.all_steps():
      mgr.delete(step)
    mgr.save(
      step,
      args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
      force=True,
    )
    mgr.wait_until_finished()
  finally:
    mgr.close()


def latest_step(directory) -> int | None:
  """The newest finished step in `directory`, or `None` if there is none (or no directory)."""
  if not os.path.isdir(directory):
    return None
  mgr = _manager(directory, None, read_only=True)
  try:
    return mgr.latest_step()
  finally:
    mgr.close()


def restore_state(directory, like, *, step: int | None = None) -> StateCheckpoint | None:
  """Restore a state saved by `save_state` into the structure of `like`.

  Args:
    directory: checkpoint directory.
    like: a pytree with the structure, shapes and dtypes of the saved state (e.g. a fresh init).
    step: which step; `None` is the latest.

  Returns:
    `StateCheckpoint(state, metadata, step)`, or `None` when the directory has no checkpoint yet
    (a fresh run; an explicit `step` that is missing raises instead).

  Raises:
    ValueError: a partial checkpoint, wrong format/version, or a state of another structure.
  """
  import orbax.checkpoint as ocp

  if not os.path.isdir(directory):
    if step is None:
      return None
    _check_dir(directory)
  mgr = _manager(directory, ("state", "meta"), read_only=True)
  try:
    if step is None and not mgr.all_steps():
      return None
    step = _pick_step(directory, mgr, step)
    _check_items(directory, step, ("meta",))
    meta = _restore_meta(directory, mgr, step, STATE_FORMAT)
    _check_items(directory, step, ("state",))
    leaves, treedef = jax.tree_util.tree_flatten(like)
    want = [{"shape": list(np.shape(x)), "dtype": str(np.asarray(x).dtype)} for x in leaves]
    if meta.get("treedef") != str(treedef) or meta.get("leaves") != want:
      raise ValueError(
        f"checkpoint {os.fspath(directory)!r} step {step}: the saved state "
        f"({len(meta.get('leaves', []))} leaves, {meta.get('treedef')}) does not "
        f"match `like` ({len(want)} leaves, {treedef})"
      )
    try:
      state = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(like))).state
    except Exception as e:
      raise ValueError(
        f"checkpoint {os.fspath(directory)!r} step {step}: cannot read item "
        f"'state' ({type(e).__name__}: {str(e)[:300]})"
      ) from None
  finally:
    mgr.close()
  return StateCheckpoint(state, meta.get("metadata", {}), step)
