"""Per-controller results of the Table 1 experiment, small enough to keep, and their files.

A closed-loop run records every channel at every step (``(walkers, T, C)``: gigabytes at the
large config's 1024 walkers); the table and the figures need only stride-level numbers. A
:class:`ControllerResult` holds those. :mod:`mpipjax.paper.table1` writes one file per controller
under ``<out_dir>/parts/`` as soon as that controller's walk is done, plus the fitted IP. With
``--resume`` a later run reuses the parts whose fingerprint matches and computes only the rest.
An experiment cut short by a time limit then loses at most the controller in progress, and the
controllers of one table can be walked in separate calls (e.g. a GPU lent 10 minutes at a time).

Files are NPZ without pickles (``np.load(allow_pickle=False)``), versioned (``FORMAT``), and
stamped with a SHA-256 fingerprint of everything that decides their numbers:
- the resolved config, except names, paths, threads, the controller list and the sections
  Table 1 does not read (``[tune]``, ``[export]``, ``[sweep]``); for the controllers that run
  no MPC, the ``[mpc]`` settings other than the knee channel are left out too (an MPC
  ablation started from a copy of a table's ``parts/`` walks only the MPIP rows);
- the walker's committed parameters (the file the config's ``walker`` names) and the MuJoCo
  version;
- the IP's arrays;
- the controller's name.
Reusing a part with another fingerprint is an error, never a silent mix; so is loading one that
lacks a field (none is filled in: rebuild the file), but for the metrics a model does not define
(``OPTIONAL_METRICS``) and Fig. 4's observations, which only MPIP knee has. Code changes are not
in the fingerprint: after changing the simulator or a controller, run without ``--resume``.
Per-stride arrays are stored up to the last stride slot any walker uses and padded back on load.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from mpipjax import checkpoint
from mpipjax import config as config_lib
from mpipjax.biomech import metrics as metrics_lib
from mpipjax.data import Demonstrations
from mpipjax.primitives import IPModel

FORMAT = 2  # 2: ankle_asymmetry among the extra fields
YARDSTICK_FORMAT = 1  # of the best-fixed-curve searches' fingerprint
# Settings that do not change a number of the table.
_NOT_FINGERPRINTED = ("name", "out_dir", "threads", "tune", "export", "sweep", "gaitlab")
# controllers that never run the MPC: their parts serve every MPC ablation of the same table
MPC_FREE = (
  "passive",
  "quasi_passive",
  "reactive_ip",
  "impedance",
  "best_fixed_knee",
  "best_fixed_muscle",
  "best_fixed_intact_knee",
  "best_fixed_medial_knee",
)
# Stride metrics a result may lack (None: not defined for the model; `save_result` stores no
# entry): the medial knee impulses of the planar model. Any other missing field refuses the file.
OPTIONAL_METRICS = ("medial_knee_impulse_r", "medial_knee_impulse_l")
# The per-stride measures beside the metrics that Table 1 reads (`eval.report.tabulate`), as
# `eval.results.controller_result` computes them.
EXTRA_FIELDS = ("knee_cost_impulse", "knee_contact_impulse_l", "offset_command", "ankle_asymmetry")
# The entries of a result's JSON ``meta`` (`save_result`).
_META_FIELDS = ("name", "forecast", "knee_strides", "body_mass", "stride_slots")


class ControllerResult(NamedTuple):
  """What Table 1 and Figs. 4-5 need from one controller's closed-loop run.

  Attributes:
    name: the controller.
    metrics: :class:`metrics.StrideMetrics` as NumPy ``(walkers, S)`` arrays (``None`` fields:
      not defined for this model, e.g. the planar model's medial impulse).
    extra: further per-stride measures ``(walkers, S)`` by name (cost knee impulse, ...).
    fell: ``(walkers,)`` bool.
    lds: ``(walkers,)`` local dynamic stability (1/stride) over each walker's first
      ``eval.lds_strides`` counted strides; NaN for a walker with fewer.
    forecast: latent channel -> {phase ahead: NRMSE or None}; None without a filter.
    knee_curve: ``(2, G)`` mean and sd of the cost knee channel (body weights) over the gait
      cycle, on a uniform grid of G points from 0 to 100%.
    knee_strides: how many strides the curve averages.
    fig4_observations: for MPIP knee, the filter's observations (NaN: not observed) up to the
      tick Fig. 4 shows; None otherwise.
    body_mass: kg.
  """

  name: str
  metrics: metrics_lib.StrideMetrics
  extra: Mapping[str, np.ndarray]
  fell: np.ndarray
  lds: np.ndarray
  forecast: Mapping[str, Any] | None
  knee_curve: np.ndarray
  knee_strides: int
  fig4_observations: np.ndarray | None
  body_mass: float


# ---- fingerprints ---------------------------------------------------------------------------


def _sha(*parts: str) -> str:
  h = hashlib.sha256()
  for p in parts:
    h.update(p.encode())
    h.update(b"\0")
  return h.hexdigest()


def walker_digest(name: str) -> str:
  """SHA-256 of a committed walker parameter set (parameters and metadata) and the MuJoCo
  version: a re-tuned walker under the same name is another walker."""
  import mujoco

  from mpipjax.sim import walker as walker_lib

  params, meta = walker_lib.load_params(name)
  h = hashlib.sha256(json.dumps([mujoco.__version__, meta], sort_keys=True, default=str).encode())
  for a in (params.reflex, params.init):
    h.update(np.ascontiguousarray(np.asarray(a, np.float32)).tobytes())
  return h.hexdigest()


def _config_json(cfg, sections=None, mpc_free=False, yardstick=False) -> str:
  d = config_lib.to_dict(cfg)
  if not yardstick:  # the best-fixed-curve search's settings change only the best_fixed rows
    d.pop("yardstick", None)
  keep = {
    k: v
    for k, v in d.items()
    if k not in _NOT_FINGERPRINTED and (sections is None or k in sections)
  }
  if "eval" in keep:  # which rows a table has changes no row's numbers
    keep["eval"] = {k: v for k, v in keep["eval"].items() if k != "controllers"}
  if mpc_free and "mpc" in keep:  # of the MPC settings, such a controller sees only this one
    keep["mpc"] = {"knee_channel": keep["mpc"]["cost"]["knee_channels"][0]}
  if "walker" in keep:
    keep["walker_digest"] = walker_digest(cfg.walker.params)
  return json.dumps(keep, sort_keys=True)


def demos_digest(demos: Demonstrations) -> str:
  """SHA-256 of demonstrations' channels (name, group, unit), sample rate and samples."""
  chans = [[c.name, c.group, c.unit] for c in demos.schema.channels]
  h = hashlib.sha256(json.dumps([chans, demos.sample_rate]).encode())
  for a in demos.trajectories:
    a = np.ascontiguousarray(a, np.float64)
    h.update(np.asarray(a.shape, np.int64).tobytes())
    h.update(a.tobytes())
  return h.hexdigest()


def ip_fingerprint(cfg, demos: Demonstrations | None = None) -> str:
  """What decides the IP: the walker, the demonstrations (their settings, or their digest
  when given) and the fit settings.

  Given demonstrations equal in content to the run's own (``<run_dir>/demos.npz``, which a run
  that simulated them wrote) are the simulated ones: ``reproduce --resume --demos
  <run_dir>/demos.npz`` resumes the run's IP.
  """
  if demos is not None and _is_run_demos(cfg, demos):
    demos = None
  source = (
    "simulated:" + _config_json(cfg, ("world", "walker", "demos"))
    if demos is None
    else "given:" + demos_digest(demos)
  )
  return _sha(f"ip/{FORMAT}", source, _config_json(cfg, ("ip",)))


def _is_run_demos(cfg, demos: Demonstrations) -> bool:
  """Whether `demos` equal, in content, the demonstrations this config's run simulated into its
  folder (``<run_dir>/demos.npz``; one that ``mpipjax simulate`` wrote there with other
  settings, its ``demos.config.json`` says so, is not the run's own)."""
  own = os.path.join(cfg.run_dir, "demos.npz")
  if cfg.demos.source == "file" or not os.path.isfile(own):
    return False
  beside = os.path.join(cfg.run_dir, "demos.config.json")
  if os.path.exists(beside):
    sim = ("world", "walker", "demos")
    try:
      if _config_json(config_lib.load(beside), sim) != _config_json(cfg, sim):
        return False
    except (OSError, ValueError):
      return False
  try:
    return demos_digest(Demonstrations.load_npz(own)) == demos_digest(demos)
  except ValueError:
    return False


def model_digest(model: IPModel) -> str:
  arrays = checkpoint.model_arrays(model)
  h = hashlib.sha256(model.basis.kind.encode())
  for k in sorted(arrays):
    a = np.ascontiguousarray(arrays[k])
    h.update(k.encode() + str(a.dtype).encode() + np.asarray(a.shape, np.int64).tobytes())
    h.update(a.tobytes())
  return h.hexdigest()


def result_fingerprint(cfg, model: IPModel, name: str) -> str:
  """What decides one controller's result: the config, the IP and the controller's name. For
  the controllers in :data:`MPC_FREE` the ``[mpc]`` settings other than ``knee_channel`` (their
  knee-cost column and Fig. 5 curve) are left out."""
  return _sha(
    f"result/{FORMAT}",
    _config_json(cfg, mpc_free=name in MPC_FREE, yardstick=name.startswith("best_fixed_")),
    model_digest(model),
    name,
  )


def yardstick_fingerprint(cfg, cost: str) -> str:
  """What decides a best-fixed-curve search: the world, the walker, the prosthesis tick and
  engine of ``[eval]`` (its walkers the search never sees), ``[yardstick]``, the quasi-passive
  amplitude it is measured against, the knee channel and the cost. Settings at 0, false or none
  (features switched off, as a later option's default is) are left out, so adding such an
  option keeps the searches already made."""
  d = json.loads(_config_json(cfg, ("world", "walker", "eval", "yardstick"), yardstick=True))
  d["eval"] = {k: v for k, v in d["eval"].items() if k in ("prosthesis_every", "engine")}
  d["yardstick"] = {k: v for k, v in d["yardstick"].items() if not k.startswith("identify_")}
  d = {
    k: {kk: vv for kk, vv in v.items() if vv not in (0, None, False)} if isinstance(v, dict) else v
    for k, v in d.items()
  }
  return _sha(
    f"yardstick/{YARDSTICK_FORMAT}",
    json.dumps(d, sort_keys=True),
    repr(cfg.demos.quasi_passive),
    repr(cfg.mpc.cost.knee_channels[0]),
    cost,
  )


def identification_fingerprint(cfg, ip_fp: str, curves) -> str:
  """What decides the identification table: the IP, the training walkers' settings (as a
  search's) and the best curves whose directions it measures."""
  return _sha(
    f"identification/{YARDSTICK_FORMAT}",
    ip_fp,
    yardstick_fingerprint(cfg, "identification"),
    repr((cfg.yardstick.identify_directions, cfg.yardstick.identify_step)),
    json.dumps([[float(x) for x in c] for c in curves]),
  )


# ---- files ----------------------------------------------------------------------------------


def _write(path: str, arrays: dict) -> None:
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  tmp = path + ".tmp.npz"
  np.savez_compressed(tmp, **arrays)
  os.replace(tmp, path)  # a run killed mid-write leaves no half file under the real name


def _open(path: str, kind: str, fingerprint: str) -> dict:
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: no such {kind} file")
  try:
    with np.load(path, allow_pickle=False) as z:
      data = {k: z[k] for k in z.files}
  except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
    raise ValueError(f"{path}: cannot read it as a Table 1 {kind} file ({e})") from None
  for key in ("format", "kind", "fingerprint"):
    if key not in data:
      raise ValueError(f"{path}: not an mpipjax Table 1 {kind} file (no {key!r} entry)")
  if int(data["format"]) != FORMAT:
    raise ValueError(
      f"{path}: file format {int(data['format'])}, this mpipjax reads format "
      f"{FORMAT}; run without --resume to recompute it"
    )
  if str(data["kind"]) != kind:
    raise ValueError(f"{path}: holds a {str(data['kind'])!r}, expected a {kind!r}")
  if str(data["fingerprint"]) != fingerprint:
    raise ValueError(
      f"{path}: made with another configuration or IP than this run's (fingerprint "
      f"{str(data['fingerprint'])[:12]} vs {fingerprint[:12]}); run without --resume, or "
      f"remove {os.path.dirname(path)}"
    )
  return data


def _header(kind: str, fingerprint: str) -> dict:
  return {
    "format": np.asarray(FORMAT),
    "kind": np.asarray(kind),
    "fingerprint": np.asarray(fingerprint),
  }


def save_ip(path: str, model: IPModel, correlation: Mapping, fingerprint: str) -> None:
  """The fitted IP and the training data's offset-load correlation (the table reports it)."""
  arrays = {f"model/{k}": v for k, v in checkpoint.model_arrays(model).items()}
  meta = {
    "layout": checkpoint.layout_to_json(model.layout),
    "basis_kind": model.basis.kind,
    "correlation": dict(correlation),
  }
  _write(
    path,
    {**_header("ip", fingerprint), **arrays, "meta": np.asarray(json.dumps(meta, default=float))},
  )


def stored_fingerprint(path: str) -> str:
  """The fingerprint a part file was written with (to load a file the caller vouches for)."""
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: no such file")
  try:
    with np.load(path, allow_pickle=False) as z:
      return str(z["fingerprint"])
  except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
    raise ValueError(f"{path}: not a part file ({e})") from None


def load_ip(path: str, fingerprint: str) -> tuple[IPModel, dict]:
  data = _open(path, "ip", fingerprint)
  try:
    meta = json.loads(str(data["meta"]))
    arrays = {k[len("model/") :]: v for k, v in data.items() if k.startswith("model/")}
    model = checkpoint.model_from_arrays(
      checkpoint.layout_from_json(meta["layout"]),
      meta["basis_kind"],
      arrays,
      dtype=arrays["weight_mean"].dtype,
    )
    return model, meta["correlation"]
  except (KeyError, ValueError, TypeError) as e:
    raise ValueError(f"{path}: malformed ip file ({e})") from None


def save_result(path: str, result: ControllerResult, fingerprint: str) -> None:
  valid = np.asarray(result.metrics.valid)
  slots = valid.shape[1]
  used = int(np.nonzero(valid.any(0))[0].max()) + 1 if valid.any() else 0
  arrays = {
    f"metrics/{f}": np.asarray(v)[:, :used]
    for f, v in result.metrics._asdict().items()
    if v is not None
  }
  arrays.update({f"extra/{k}": np.asarray(v)[:, :used] for k, v in result.extra.items()})
  if result.fig4_observations is not None:
    arrays["fig4_observations"] = np.asarray(result.fig4_observations)
  forecast = (
    None
    if result.forecast is None
    else {ch: [[float(k), v] for k, v in d.items()] for ch, d in result.forecast.items()}
  )
  meta = {
    "name": result.name,
    "forecast": forecast,
    "knee_strides": result.knee_strides,
    "body_mass": result.body_mass,
    "stride_slots": slots,
  }
  _write(
    path,
    {
      **_header("controller result", fingerprint),
      **arrays,
      "fell": np.asarray(result.fell, bool),
      "lds": np.asarray(result.lds),
      "knee_curve": np.asarray(result.knee_curve),
      "meta": np.asarray(json.dumps(meta, default=float)),
    },
  )


def _pad(a: np.ndarray, slots: int) -> np.ndarray:
  """Per-stride ``(walkers, used)`` back to ``(walkers, slots)`` (zeros; ``valid`` False)."""
  out = np.zeros((a.shape[0], slots), a.dtype)
  out[:, : a.shape[1]] = a
  return out


def _required(path: str, data: Mapping, key: str, label: str = ""):
  """`data[key]`, or a ValueError naming the file and the missing field (``label + key``)."""
  if key not in data:
    raise ValueError(
      f"{path}: no {label + key!r} field (written by an older mpipjax, or damaged); rebuild "
      f"it: run without --resume (or remove the file)"
    )
  return data[key]


def load_result(path: str, fingerprint: str) -> ControllerResult:
  """A controller's result saved by :func:`save_result`.

  Every field must be in the file, but those that may legitimately be absent: the metrics in
  :data:`OPTIONAL_METRICS` (None: not defined for the model) and ``fig4_observations`` (only
  MPIP knee has them). Extras beyond :data:`EXTRA_FIELDS` are loaded as well.

  Raises:
    ValueError: another fingerprint or format, a field missing (the message names the file and
      the field, and that the file must be rebuilt), or a malformed value.
  """
  data = _open(path, "controller result", fingerprint)
  try:
    meta = json.loads(str(_required(path, data, "meta")))
    if not isinstance(meta, dict):
      raise TypeError(f"meta is {type(meta).__name__}, not an object")
  except (json.JSONDecodeError, TypeError) as e:
    raise ValueError(f"{path}: malformed controller result file ({e})") from None
  m = {k: _required(path, meta, k, "meta/") for k in _META_FIELDS}
  arrays = {k: _required(path, data, k) for k in ("fell", "lds", "knee_curve")}
  for name in EXTRA_FIELDS:
    _required(path, data, f"extra/{name}")
  metrics: dict[str, Any] = {}
  for f in metrics_lib.StrideMetrics._fields:
    key = f"metrics/{f}"
    metrics[f] = None if f in OPTIONAL_METRICS and key not in data else _required(path, data, key)
  try:
    slots = int(m["stride_slots"])
    padded: dict[str, Any] = {f: None if v is None else _pad(v, slots) for f, v in metrics.items()}
    extra = {k[len("extra/") :]: _pad(v, slots) for k, v in data.items() if k.startswith("extra/")}
    forecast = (
      None
      if m["forecast"] is None
      else {ch: {float(k): v for k, v in pairs} for ch, pairs in m["forecast"].items()}
    )
    return ControllerResult(
      name=m["name"],
      metrics=metrics_lib.StrideMetrics(**padded),
      extra=extra,
      fell=arrays["fell"],
      lds=arrays["lds"],
      forecast=forecast,
      knee_curve=arrays["knee_curve"],
      knee_strides=int(m["knee_strides"]),
      fig4_observations=data.get("fig4_observations"),
      body_mass=float(m["body_mass"]),
    )
  except (AttributeError, ValueError, TypeError, IndexError) as e:
    raise ValueError(f"{path}: malformed controller result file ({e})") from None
