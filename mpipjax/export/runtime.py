"""The frozen MPIP controller for the prosthesis computer: NumPy and the standard library only.

This file is self-contained: copy it alone next to a controller file written by
``mpipjax.export.freeze(...).save(path)`` and run

    ctl = DeviceController.load("controller.npz")
    ctl.reset()
    command = ctl.step(sensors)          # every control tick; sensors in ctl.observed order

Each tick is the deterministic (square-root) EnBIP filter step of ``mpipjax.enkf`` (predict
without process noise, serial square-root update over the observed channels) followed by the
fixed-iteration projected-gradient MPC of ``mpipjax.mpc`` (Adam, SGD, or the fast solver
"fista": Jacobi-scaled FISTA with restart and the Newton polish of the best candidate), with the
same arithmetic and the same cost terms (the Mahalanobis term on the control weights included;
not the trust region), so it matches the JAX controller on the same inputs. The time per tick is bounded: no loop depends on the data
(the update visits at most D channels, the MPC runs a fixed number of iterations for a fixed
number of candidate starts).

Safety (every event is counted in ``counters``):

* a non-finite or masked-out sensor value is unobserved; so is a value outside the trained range
  widened by the file's ``sensor_gate`` (a glitch, not a person);
* a non-finite filter state resets the filter to its prior;
* lock on the gait (``DeviceController._setup_lock``, ``diagnostics()``): the filter counts as
  lost when its innovations over a quarter stride grow to the signals' own variance, its phase
  velocity leaves the trained range, or a time gap or sensor outage of a stride leaves the
  phase unknown; while lost the command is the *safe command* (the IP prior's mean control over
  the stride: the trained passive offset, within the bounds) and the runtime re-locks by itself:
  it searches the phase (and velocity) at which the IP prior mean best explains the last half
  stride of sensor values and re-seeds the ensemble from the prior members there;
* a non-finite MPC result falls back to the IP mean command (the prior's control at the current
  phase);
* the command is clipped to the trained command range and is never NaN.

The file is a ``.npz`` (no pickle) with a JSON ``header`` (format, schema version, channels and
units, rates, bounds, settings, SHA-256 of every array and of the header itself). ``load`` refuses
a file whose format, version or checksums do not match, with the reason.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import zipfile
from typing import Any

import numpy as np

FORMAT = "mpipjax.frozen_controller"
SCHEMA_VERSION = 1
HEADER_KEY = "header"


class ControllerFileError(ValueError):
  """A controller file that this runtime refuses (the message gives the reason)."""


# ---- file format -----------------------------------------------------------------------------


def array_sha256(a: np.ndarray) -> str:
  """SHA-256 over an array's dtype, shape and C-order bytes."""
  a = np.asarray(a, order="C")
  h = hashlib.sha256()
  h.update(a.dtype.str.encode())
  h.update(repr(tuple(a.shape)).encode())
  h.update(a.tobytes())
  return h.hexdigest()


def header_sha256(header: dict) -> str:
  """SHA-256 of the canonical JSON of `header` without its own ``header_sha256`` entry."""
  body = {k: v for k, v in header.items() if k != "header_sha256"}
  return hashlib.sha256(
    json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()
  ).hexdigest()


def write(path, header: dict, arrays: dict) -> None:
  """Write a controller file: `arrays` plus the JSON header (checksums are filled in here)."""
  if HEADER_KEY in arrays:
    raise ValueError(f"arrays: the name {HEADER_KEY!r} is reserved")
  arrays = {k: np.asarray(v, order="C") for k, v in arrays.items()}
  for k, v in arrays.items():
    if v.dtype == object:
      raise ValueError(f"arrays: {k!r} has dtype object (would need pickle)")
  header = dict(
    header,
    format=FORMAT,
    schema_version=SCHEMA_VERSION,
    arrays={
      k: {"shape": list(v.shape), "dtype": v.dtype.str, "sha256": array_sha256(v)}
      for k, v in arrays.items()
    },
  )
  header["header_sha256"] = header_sha256(header)
  blob = json.dumps(header, sort_keys=True, allow_nan=False).encode()
  with open(path, "wb") as f:
    # numpy's stub lets a **dict reach savez's allow_pickle: bool; these are all arrays
    np.savez(f, **{HEADER_KEY: np.frombuffer(blob, np.uint8)}, **arrays)  # type: ignore[arg-type]


# Largest array a controller file may hold (a header claiming more is refused before allocating).
MAX_ARRAY_BYTES = 1 << 30


def _check_members(path, where: str) -> None:
  """Refuse, before NumPy allocates, a member whose `.npy` header claims more bytes than the
  member holds or than ``MAX_ARRAY_BYTES`` (a corrupt or hostile header)."""
  with zipfile.ZipFile(path) as z:
    for info in z.infolist():
      with z.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
          shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        else:
          shape, _, dtype = np.lib.format.read_array_header_2_0(f)
      n_bytes = math.prod(shape) * dtype.itemsize
      if n_bytes > MAX_ARRAY_BYTES or n_bytes > info.file_size:
        raise ControllerFileError(
          f"{where}: member {info.filename!r} claims {n_bytes} bytes in {info.file_size} "
          "(corrupt header)"
        )


def read(path) -> tuple[dict, dict]:
  """Read and verify a controller file. Returns `(header, arrays)`.

  Raises:
    ControllerFileError: unreadable or corrupt file (any failure of reading it, whatever the
      cause), wrong format or schema version, an edited header, a missing or extra array, or an
      array whose SHA-256 does not match.
  """
  where = os.fspath(path)
  try:
    if not zipfile.is_zipfile(path):
      raise ControllerFileError(f"{where}: unreadable or corrupt file (not an .npz archive)")
    _check_members(path, where)
    with np.load(path, allow_pickle=False) as f:
      names = set(f.files)
      if HEADER_KEY not in names:
        raise ControllerFileError(f"{where}: not a controller file (no {HEADER_KEY!r} entry)")
      raw = f[HEADER_KEY]
      data = {k: f[k] for k in names - {HEADER_KEY}}
  except ControllerFileError:
    raise
  except Exception as e:  # noqa: BLE001  the file is untrusted: any failure is a refusal
    raise ControllerFileError(
      f"{where}: unreadable or corrupt file ({type(e).__name__}: {e})"
    ) from None
  try:
    header = json.loads(raw.tobytes().decode())
  except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
    raise ControllerFileError(f"{where}: header is not valid JSON ({e})") from None
  if not isinstance(header, dict):
    raise ControllerFileError(f"{where}: header is not a JSON object")
  if header.get("format") != FORMAT:
    raise ControllerFileError(f"{where}: format {header.get('format')!r}, expected {FORMAT!r}")
  if header.get("schema_version") != SCHEMA_VERSION:
    raise ControllerFileError(
      f"{where}: schema version {header.get('schema_version')!r}, this "
      f"runtime reads version {SCHEMA_VERSION}"
    )
  try:
    intact = header.get("header_sha256") == header_sha256(header)
  except (TypeError, ValueError) as e:  # NaN or a non-JSON value in a hand-made header
    raise ControllerFileError(f"{where}: header cannot be checksummed ({e})") from None
  if not intact:
    raise ControllerFileError(
      f"{where}: header checksum mismatch (the header was edited or corrupted)"
    )
  specs = header.get("arrays")
  if not isinstance(specs, dict):
    raise ControllerFileError(f"{where}: header lists no arrays")
  if set(specs) != set(data):
    raise ControllerFileError(
      f"{where}: arrays {sorted(data)} differ from the header's {sorted(specs)}"
    )
  for k, spec in specs.items():
    a = data[k]
    if not isinstance(spec, dict):
      raise ControllerFileError(f"{where}: header entry of array {k!r} is not an object")
    if a.dtype.str != spec.get("dtype") or list(a.shape) != spec.get("shape"):
      raise ControllerFileError(
        f"{where}: array {k!r} is {a.dtype.str}{list(a.shape)}, the "
        f"header says {spec.get('dtype')}{spec.get('shape')}"
      )
    if array_sha256(a) != spec.get("sha256"):
      raise ControllerFileError(f"{where}: checksum mismatch for array {k!r}")
  return header, data


# ---- contents ----------------------------------------------------------------------------------

_FLOAT_ARRAYS = (
  "basis_centers",
  "basis_width",
  "initial_ensemble",
  "prior_weights",
  "observation_noise",
  "sensor_lo",
  "sensor_hi",
  "command_lo",
  "command_hi",
  "mean_control_weights",
  "control_lo",
  "control_hi",
  "prior_control_mean",
  "prior_weight_cov",
  "random_unit_starts",
  "cost_coefficients",
  "learning_rates",
  "quadrature_x01",
  "quadrature_w01",
)
_INDEX_ARRAYS = ("observed_index", "control_index", "control_weight_index", "other_weight_index")


def _number(where: str, x, name: str, lo: float = -math.inf, positive: bool = False) -> float:
  """A finite real number from the header (bool and strings are not numbers)."""
  if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
    raise ControllerFileError(f"{where}: {name} is {x!r}, expected a finite number")
  if (positive and not x > 0) or x < lo:
    bound = "> 0" if positive else f">= {lo:g}"
    raise ControllerFileError(f"{where}: {name} is {x!r}, expected {bound}")
  return float(x)


def _count(where: str, x, name: str, minimum: int) -> int:
  if isinstance(x, bool) or not isinstance(x, int) or x < minimum:
    raise ControllerFileError(f"{where}: {name} is {x!r}, expected an integer >= {minimum}")
  return x


def validate(header: dict, arrays: dict, where: str = "controller file") -> None:
  """Check a verified file's contents before the first tick: finite bounds with `lo < hi`,
  positive rates and noises, an ensemble of at least 2 members, channel indices in range and
  consistent shapes. The checksums prove the file is what was written, not that it is sane.

  Raises:
    ControllerFileError: the first problem found, naming the entry.
  """

  def fail(msg):
    raise ControllerFileError(f"{where}: {msg}")

  def get(obj, *keys):
    for k in keys:
      if not isinstance(obj, dict) or k not in obj:
        fail(f"header has no {'.'.join(keys)!r}")
      obj = obj[k]
    return obj

  need = set(_FLOAT_ARRAYS) | set(_INDEX_ARRAYS)
  if get(header, "basis_kind") == "vonmises":
    need |= {"gl_x01", "gl_w01"}
  if header["basis_kind"] == "polynomial":
    need |= {"legendre_coeffs"}
  if header["basis_kind"] not in ("gaussian", "vonmises", "polynomial"):
    fail(f"basis_kind {header['basis_kind']!r} is unknown to this runtime")
  for k in sorted(need):
    if k not in arrays:
      fail(f"array {k!r} is missing")
  for k in _FLOAT_ARRAYS + ("gl_x01", "gl_w01", "legendre_coeffs"):
    if k in arrays and np.asarray(arrays[k]).dtype.kind != "f":
      fail(f"array {k!r} has dtype {np.asarray(arrays[k]).dtype}, expected floating point")
  for k in _INDEX_ARRAYS:
    if np.asarray(arrays[k]).dtype.kind not in "iu" or np.asarray(arrays[k]).ndim != 1:
      fail(f"array {k!r} must be a 1-D integer array")
  a = {k: np.asarray(v) for k, v in arrays.items()}
  names, groups, units = (get(header, "channels", k) for k in ("names", "groups", "units"))
  if not (isinstance(names, list) and isinstance(groups, list) and isinstance(units, list)):
    fail("channels.names / groups / units must be lists")
  d = len(names)
  if d == 0 or len(groups) != d or len(units) != d:
    fail(f"channels: {d} names, {len(groups)} groups, {len(units)} units")
  if not all(isinstance(n, str) for n in names) or len(set(names)) != d:
    fail("channels.names must be distinct strings")
  b = _count(where, get(header, "n_basis"), "n_basis", 1)
  if not isinstance(get(header, "cyclic"), bool):
    fail(f"cyclic is {header['cyclic']!r}, expected true or false")
  rates = get(header, "rates")
  sample_rate = _number(where, get(rates, "sample_rate"), "rates.sample_rate", positive=True)
  control_rate = _number(where, get(rates, "control_rate"), "rates.control_rate", positive=True)
  if not math.isfinite(sample_rate / control_rate):
    fail("rates: sample_rate / control_rate is not finite")
  filt = get(header, "filter")
  _number(where, get(filt, "wrap_pull"), "filter.wrap_pull", lo=0.0)
  if filt["wrap_pull"] > 1:
    fail(f"filter.wrap_pull is {filt['wrap_pull']!r}, expected a number in [0, 1]")

  def shape(k, expected):
    if a[k].shape != expected:
      fail(f"array {k!r} has shape {a[k].shape}, expected {expected}")

  def finite(k):
    if not np.all(np.isfinite(a[k])):
      fail(f"array {k!r} holds non-finite values")

  def index(k, n, what):
    i = a[k]
    if i.size and (i.min() < 0 or i.max() >= n):
      fail(f"array {k!r} holds {i.tolist()}, outside the {n} {what}")

  shape("basis_centers", (b,))
  shape("basis_width", ())
  for k in ("basis_centers", "basis_width"):
    finite(k)
  if not a["basis_width"] > 0:
    fail(f"basis_width is {float(a['basis_width'])}, expected > 0")
  n_w = d * b
  ens = a["initial_ensemble"]
  if ens.ndim != 2 or ens.shape[1] != 2 + n_w:
    fail(f"array 'initial_ensemble' has shape {ens.shape}, expected (E, {2 + n_w})")
  e = ens.shape[0]
  if e < 2:
    fail(f"ensemble of {e} member(s); the filter needs at least 2")
  shape("prior_weights", (e, n_w))
  for k in ("initial_ensemble", "prior_weights"):
    finite(k)
  shape("observation_noise", (d,))
  finite("observation_noise")
  if not np.all(a["observation_noise"] > 0):
    fail(f"observation_noise {a['observation_noise'].tolist()}: every noise must be > 0")
  for k in ("sensor_lo", "sensor_hi"):
    shape(k, (d,))
    if np.isnan(a[k]).any():
      fail(f"array {k!r} holds NaN")
  if not np.all(a["sensor_lo"] < a["sensor_hi"]):
    fail("sensor_lo must be below sensor_hi in every channel")
  index("observed_index", d, "channels")
  index("control_index", d, "channels")
  n_obs, c = a["observed_index"].shape[0], a["control_index"].shape[0]
  if n_obs == 0 or c == 0:
    fail(f"{n_obs} observed and {c} control channels; need at least one of each")
  if len(set(a["observed_index"].tolist())) != n_obs:
    fail("observed_index repeats a channel")
  for k in ("command_lo", "command_hi"):
    shape(k, (c,))
    finite(k)
  if not np.all(a["command_lo"] < a["command_hi"]):
    fail(
      f"command bounds [{a['command_lo'].tolist()}, {a['command_hi'].tolist()}]: expected lo < hi"
    )
  shape("mean_control_weights", (c, b))
  finite("mean_control_weights")
  index("control_weight_index", n_w, "weights")
  index("other_weight_index", n_w, "weights")
  n_u = a["control_weight_index"].shape[0]
  if n_u != c * b or n_u + a["other_weight_index"].shape[0] != n_w:
    fail(f"{n_u} control weights and {a['other_weight_index'].shape[0]} others, of {n_w}")
  for k in ("control_lo", "control_hi", "prior_control_mean"):
    shape(k, (n_u,))
    finite(k)
  if not np.all(a["control_lo"] <= a["control_hi"]):
    fail("control_lo must not exceed control_hi")
  shape("prior_weight_cov", (n_w, n_w))
  finite("prior_weight_cov")
  starts = a["random_unit_starts"]
  if starts.ndim != 2 or starts.shape[1] != n_u:
    fail(f"array 'random_unit_starts' has shape {starts.shape}, expected (K, {n_u})")
  finite("random_unit_starts")
  m = get(header, "mpc")
  iterations = _count(where, get(m, "iterations"), "mpc.iterations", 0)
  _count(where, get(m, "n_candidates"), "mpc.n_candidates", 1)
  shape("learning_rates", (iterations,))
  finite("learning_rates")
  for k in (
    "shrinkage",
    "ridge",
    "prior_blend",
    "signal_horizon",
    "control_horizon",
    "covariance_epsilon",
  ):
    _number(where, get(m, k), f"mpc.{k}", lo=0.0)
  if m.get("optimizer") == "adam":
    for k in ("adam_b1", "adam_b2", "adam_eps", "adam_eps_root"):
      _number(where, get(m, k), f"mpc.{k}", lo=0.0)
  cost = get(header, "cost")
  terms = get(cost, "term_names")
  if not isinstance(terms, list) or a["cost_coefficients"].shape != (len(terms),):
    fail("cost.term_names and cost_coefficients differ in length")
  finite("cost_coefficients")
  for k in ("knee_force_reduction", "knee_force_increase", "muscle_force_reduction"):
    if k not in terms:
      fail(f"cost.term_names lacks {k!r}")
  for k in ("ankle_symmetry", "control_change"):
    if k not in terms:
      fail(f"cost.term_names lacks {k!r}")
  _number(where, get(cost, "symmetry_shift"), "cost.symmetry_shift")
  ch = get(cost, "channels")
  for k in ("knee", "muscle"):
    idx = get(ch, k)
    if not isinstance(idx, list) or not all(
      isinstance(i, int) and not isinstance(i, bool) and 0 <= i < d for i in idx
    ):
      fail(f"cost.channels.{k} is {idx!r}, expected channel indices in [0, {d})")
  for k in ("prosthesis_ankle", "intact_ankle"):
    i = ch.get(k)
    if i is not None and (isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < d):
      fail(f"cost.channels.{k} is {i!r}, expected a channel index in [0, {d}) or null")
  for k in ("quadrature_x01", "quadrature_w01", "gl_x01", "gl_w01"):
    if k in a:
      if a[k].ndim != 1:
        fail(f"array {k!r} must be 1-D")
      finite(k)
  if a["quadrature_x01"].shape != a["quadrature_w01"].shape:
    fail("quadrature_x01 and quadrature_w01 differ in shape")
  if "gl_x01" in need and a["gl_x01"].shape != a["gl_w01"].shape:
    fail("gl_x01 and gl_w01 differ in shape")
  if header["basis_kind"] == "polynomial":
    shape("legendre_coeffs", (b, b))
    finite("legendre_coeffs")
  relock = header.get("relock")  # files written before the lock monitor have none: defaults
  if relock is not None:
    if not isinstance(relock, dict):
      fail(f"relock is {relock!r}, expected a table of the lock monitor's settings")
    unknown = sorted(set(relock) - set(RELOCK_DEFAULTS))
    if unknown:
      fail(f"relock has unknown entries {unknown}; known: {sorted(RELOCK_DEFAULTS)}")
    if not isinstance(relock.get("enabled", True), bool):
      fail(f"relock.enabled is {relock['enabled']!r}, expected true or false")
    for k, v in relock.items():
      if k == "search_phases":
        _count(where, v, "relock.search_phases", 1)
      elif k == "reseed_spread":
        _number(where, v, "relock.reseed_spread", lo=0.0)
      elif k == "velocity_range":
        _number(where, v, "relock.velocity_range", lo=1.0)
      elif k != "enabled":
        _number(where, v, f"relock.{k}", positive=True)


# ---- basis -----------------------------------------------------------------------------------


class _Basis:
  """NumPy twin of ``mpipjax.basis.Basis`` (evaluate, Gram, horizon Gram)."""

  def __init__(self, kind: str, centers, width, gl_x01, gl_w01, legendre):
    self.kind = kind
    self.centers = np.asarray(centers, np.float64)
    self.width = float(width)
    self.n = self.centers.shape[0]
    self.periodic = kind == "vonmises"
    self.gl_x01, self.gl_w01 = gl_x01, gl_w01
    self.legendre = legendre
    c = self.centers
    if kind == "gaussian":
      h = self.width
      mid = 0.5 * (c[:, None] + c[None, :])
      # erf is scalar (math.erf): evaluate it once per distinct midpoint.
      self._mid, self._mid_index = np.unique(mid, return_inverse=True)
      self._mid_index = self._mid_index.reshape(mid.shape)
      self._gram_scale = (
        np.exp(-((c[:, None] - c[None, :]) ** 2) / (4 * h**2)) * h * math.sqrt(math.pi) / 2
      )
    if kind == "polynomial":
      k = np.arange(2 * self.n - 1)
      self._hankel = np.arange(self.n)[:, None] + np.arange(self.n)[None, :]
      self._pow = k + 1
    if kind == "vonmises":
      # exp(kappa cos(2 pi (phi - c)) - kappa) = exp([cos 2pi phi, sin 2pi phi, 1] @ coef):
      # one cosine and one sine per phase instead of one cosine per phase and centre.
      ang = 2 * np.pi * c
      self._trig_coef = np.stack(
        [self.width * np.cos(ang), self.width * np.sin(ang), np.ones(self.n)]
      )
      # the Gram's quadrature: sqrt(w) folded into the exponent (log w per node)
      with np.errstate(divide="ignore"):
        self._half_log_w01 = 0.5 * np.log(np.asarray(gl_w01, np.float64)) - self.width

  def evaluate(self, phi):
    """`(..., B)` features at phases `phi`."""
    phi = np.asarray(phi, np.float64)[..., None]
    if self.kind == "gaussian":
      return np.exp(-((phi - self.centers) ** 2) / (2 * self.width**2))
    if self.kind == "vonmises":
      if phi.size < 8:  # a few phases: one cosine per centre is cheaper than the product
        return np.exp(self.width * (np.cos(2 * np.pi * (phi - self.centers)) - 1.0))
      return np.exp(self._trig(phi[..., 0], -self.width) @ self._trig_coef)
    x = 2 * phi[..., 0] - 1
    out = [np.ones_like(x)]
    if self.n > 1:
      out.append(x)
    for k in range(1, self.n - 1):
      out.append(((2 * k + 1) * x * out[k] - k * out[k - 1]) / (k + 1))
    return np.stack(out, axis=-1)

  def gram(self, a: float, b: float) -> np.ndarray:
    if self.kind == "gaussian":
      h = self.width
      erf = math.erf
      diff = np.array([erf((b - m) / h) - erf((a - m) / h) for m in self._mid.tolist()])
      return self._gram_scale * diff[self._mid_index]
    if self.kind == "vonmises":
      if not b > a:  # empty (or reversed) interval: the plain rule
        x = a + (b - a) * self.gl_x01
        f = self.evaluate(x)
        return (f * ((b - a) * self.gl_w01)[:, None]).T @ f
      # rows sqrt(w_q) Phi(x_q): the weights ride in the exponent, so one exp and one product
      f = np.exp(
        self._trig(a + (b - a) * self.gl_x01, self._half_log_w01 + 0.5 * math.log(b - a))
        @ self._trig_coef
      )
      return f.T @ f
    mono = (b**self._pow - a**self._pow) / self._pow
    return self.legendre @ mono[self._hankel] @ self.legendre.T

  @staticmethod
  def _trig(phi, last) -> np.ndarray:
    """`(..., 3)` rows `[cos 2 pi phi, sin 2 pi phi, last]` (`last` broadcast)."""
    ang = 2 * np.pi * phi
    out = np.empty(ang.shape + (3,))
    np.cos(ang, out=out[..., 0])
    np.sin(ang, out=out[..., 1])
    out[..., 2] = last
    return out

  def horizon_gram(self, a: float, length: float, cyclic: bool) -> np.ndarray:
    b = a + length
    if not cyclic or self.periodic:
      return self.gram(a, b if cyclic else min(b, 1.0))
    return self.gram(a, min(b, 1.0)) + self.gram(0.0, max(b - 1.0, 0.0))


# ---- the controller --------------------------------------------------------------------------


# The clip ufunc itself (np.clip adds a Python-level wrapper that costs more than the work).
_clip: Any = getattr(getattr(np, "_core", None), "umath", None)
_clip = getattr(_clip, "clip", None) or np.clip

COUNTERS = (
  "steps",
  "unobserved_nonfinite",
  "unobserved_gated",
  "filter_resets",
  "mpc_fallbacks",
  "commands_clipped",
  "dt_invalid",
  "lock_lost",
  "relock_searches",
  "relocked",
  "unlocked_ticks",
  "time_gaps",
)
# The lock monitor's settings (``DeviceController._setup_lock``); a file's ``relock`` header
# entry overrides them.
RELOCK_DEFAULTS = {
  "enabled": True,
  "innovation_threshold": 0.75,
  "relock_threshold": 0.4,
  "lock_window_strides": 0.25,
  "search_strides": 0.5,
  "search_phases": 100,
  "reseed_spread": 0.05,
  "velocity_range": 2.0,
  "max_gap_strides": 1.0,
  "command_settle_strides": 1.0,
}


def _real_vector(x, name: str) -> np.ndarray:
  """`x` as a float64 vector: a 1-D array of real numbers (ints or floats), else ValueError."""
  try:
    a = np.asarray(x)
  except (ValueError, TypeError) as e:  # ragged nesting
    raise ValueError(f"{name}: expected a 1-D vector of real numbers ({e})") from None
  if a.dtype.kind not in "fiu":
    raise ValueError(f"{name}: expected real numbers, got dtype {a.dtype}")
  if a.ndim != 1:
    raise ValueError(f"{name}: expected a 1-D vector, got shape {a.shape}")
  return a.astype(np.float64)


def _bool_vector(x, n: int) -> np.ndarray:
  """`x` as a bool vector of length `n`: booleans only (no numbers, no strings), else ValueError."""
  try:
    a = np.asarray(x)
  except (ValueError, TypeError) as e:
    raise ValueError(f"mask: expected {n} booleans ({e})") from None
  if a.dtype.kind != "b":
    raise ValueError(f"mask: expected booleans, got dtype {a.dtype}")
  if a.shape != (n,):
    raise ValueError(f"mask: expected shape ({n},), got {a.shape}")
  return a.copy()


class DeviceController:
  """The frozen MPIP controller (see the module docstring).

  Attributes:
    header: the file's JSON header (channels, units, rates, bounds, settings).
    names, groups, units: every model channel.
    observed: names of the channels `step` reads, in order.
    control: names of the control channels `step` returns, in order.
    command_lo, command_hi: `(C,)` the trained command range every command is clipped to.
    ensemble: `(E, 2 + W)` the filter state `[phase, phase velocity, weights]` per member.
    phase: the members' circular-mean phase after the last tick.
    last_command: `(C,)` the last command returned.
    counters: event counts since construction (`reset` keeps them; `reset_counters` clears):
      steps, unobserved_nonfinite / unobserved_gated (sensor values ignored), filter_resets,
      mpc_fallbacks, commands_clipped, dt_invalid (non-finite or non-positive dt), lock_lost,
      relock_searches, relocked, unlocked_ticks (safe commands sent), time_gaps.
    locked, lock_reason: the lock state after the last tick ("innovation", "phase velocity",
      "time gap", "outage" when lost); ``diagnostics()`` gives them with the phase spread.
    safe_command: `(C,)` the command while unlocked.
  """

  def __init__(self, header: dict, arrays: dict):
    validate(header, arrays)
    self.header = header
    ch = header["channels"]
    self.names = tuple(ch["names"])
    self.groups = tuple(ch["groups"])
    self.units = tuple(ch["units"])
    self.n_channels = len(self.names)
    a = {
      k: np.asarray(v, np.float64) if v.dtype.kind == "f" else np.asarray(v)
      for k, v in arrays.items()
    }
    self._a = a
    self.n_basis = int(header["n_basis"])
    self.cyclic = bool(header["cyclic"])
    self.sample_rate = float(header["rates"]["sample_rate"])
    self.control_rate = float(header["rates"]["control_rate"])
    self.dt_steps = self.sample_rate / self.control_rate
    self.basis = _Basis(
      header["basis_kind"],
      a["basis_centers"],
      a["basis_width"],
      a.get("gl_x01"),
      a.get("gl_w01"),
      a.get("legendre_coeffs"),
    )
    self.observed_index = np.asarray(a["observed_index"], np.int64)
    self.observed = tuple(self.names[i] for i in self.observed_index)
    self.control_index = np.asarray(a["control_index"], np.int64)
    self.control = tuple(self.names[i] for i in self.control_index)
    self.initial_ensemble = a["initial_ensemble"]
    self.prior_weights = a["prior_weights"]
    self.noise = a["observation_noise"]  # already times noise_scale
    self._noise_list = self.noise.tolist()
    self._eye_channels = np.eye(self.n_channels)
    self.wrap_pull = float(header["filter"]["wrap_pull"])
    self.sensor_lo, self.sensor_hi = a["sensor_lo"], a["sensor_hi"]
    self.command_lo, self.command_hi = a["command_lo"], a["command_hi"]
    self.mean_control_weights = a["mean_control_weights"]  # (C, B) IP prior mean
    self.observe_command = bool(header["filter"].get("observe_command", False))
    e, s = self.initial_ensemble.shape
    self.n_members, self.n_state = e, s
    if s != 2 + self.n_channels * self.n_basis or self.prior_weights.shape != (e, s - 2):
      raise ValueError(
        f"initial_ensemble {self.initial_ensemble.shape} / prior_weights "
        f"{self.prior_weights.shape} do not fit {self.n_channels} channels x "
        f"{self.n_basis} basis functions"
      )
    if self.basis.kind not in ("gaussian", "vonmises", "polynomial"):
      raise ValueError(f"basis_kind {self.basis.kind!r} is unknown to this runtime")
    self.counters = dict.fromkeys(COUNTERS, 0)
    self._setup_mpc()
    self._setup_lock()
    self.reset()

  # -- construction ----------------------------------------------------------------------------

  @classmethod
  def load(cls, path) -> DeviceController:
    """Read, verify and prepare a controller file (raises ``ControllerFileError``)."""
    header, arrays = read(path)
    where = os.fspath(path)
    try:
      validate(header, arrays, where)
      return cls(header, arrays)
    except ControllerFileError:
      raise
    except Exception as e:  # noqa: BLE001  whatever a verified but wrong file provokes
      raise ControllerFileError(
        f"{os.fspath(path)}: inconsistent controller file ({type(e).__name__}: {e})"
      ) from None

  def reset(self) -> None:
    """Back to the prior ensemble (start of a walk); counters are kept."""
    self.ensemble = self.initial_ensemble.copy()
    self.phase = float(self._phase_mean(self.ensemble[:, 0]))
    self.last_command = np.clip(self._ip_command(self.ensemble), self.command_lo, self.command_hi)
    self.last_control_weights = None
    self.last_cost = math.nan
    self._reset_lock()

  def predicted_channels(self) -> np.ndarray:
    """`(D,)` the ensemble mean of every channel at the members' phases (after the last tick):
    the filter's estimate of the sensors, the latent biomechanics and the control now."""
    return self._observe(self.ensemble).mean(axis=0)

  def reset_counters(self) -> None:
    self.counters = dict.fromkeys(COUNTERS, 0)

  # -- filter (enkf.predict / update(method="sqrt")) -----------------------------------------

  def _wrap(self, phase):
    return np.mod(phase, 1.0) if self.cyclic else np.clip(phase, 0.0, 1.0)

  def _phase_mean(self, phase):
    e = phase.shape[0]
    if not self.cyclic:
      return np.add.reduce(phase) / e
    ang = 2 * np.pi * phase
    return np.mod(
      math.atan2(np.add.reduce(np.sin(ang)) / e, np.add.reduce(np.cos(ang)) / e) / (2 * np.pi), 1.0
    )

  def _observe(self, x):
    feats = self.basis.evaluate(x[:, 0])  # (E, B)
    w = x[:, 2:].reshape(x.shape[0], self.n_channels, self.n_basis)
    return np.matmul(w, feats[:, :, None])[:, :, 0]  # (E, D)

  def _predict(self, dt: float):
    x = self.ensemble
    phase = x[:, 0] + x[:, 1] * dt
    if self.cyclic:
      wrapped = phase >= 1.0
      if wrapped.any():
        w = x[:, 2:]
        x[wrapped, 2:] = w[wrapped] + self.wrap_pull * (self.prior_weights[wrapped] - w[wrapped])
    x[:, 0] = self._wrap(phase)

  def _update(self, y, used, hx=None):
    """``enkf.update(method="sqrt")``: the serial square-root update over the used channels, in
    closed form.

    Each serial step maps the augmented anomalies `z` (members x (state + channels)) to
    `(I - alpha_j h_j h_j^T / ((E - 1) s_j)) z`, `h_j` the current column of channel `j`. With
    `Y` the used channels' initial anomalies (E x m), `P = Y^T z0` and the innovation
    covariance `C = Y^T Y + (E - 1) R = L_c L_c^T` (Cholesky, `l = diag L_c`), the steps
    compose to

        s_j = l_j^2 / (E - 1),   alpha_j = 1 / (1 + sqrt(r_j / s_j)),
        z = z0 - Y U^{-1} diag(alpha / l) L_c^{-1} P,   U = I + diag(alpha) (diag(1/l) L_c^T - I),

    and the mean moves by the Kalman gain, `innovation^T C^{-1} P`: the serial arithmetic of the
    JAX scan up to rounding, in a fixed dozen operations rather than a dozen per channel.
    ``_update_serial`` is the step-by-step form, kept for a factorisation that fails."""
    x = self.ensemble
    e, n = self.n_members, self.n_state
    hx = self._observe(x) if hx is None else hx
    mean = np.add.reduce(x, axis=0) / e
    z = np.empty((e, n + self.n_channels))
    np.subtract(x, mean, out=z[:, :n])
    if self.cyclic:
      pm = self._phase_mean(x[:, 0])
      mean[0] = pm
      z[:, 0] = np.mod(x[:, 0] - pm + 0.5, 1.0) - 0.5
    hbar = np.add.reduce(hx, axis=0) / e
    np.subtract(hx, hbar, out=z[:, n:])
    x_new = z[:, :n]
    channels = np.flatnonzero(used)
    if channels.shape[0]:
      em1 = e - 1
      y_anom = z[:, n + channels]  # (E, m)
      p = np.dot(y_anom.T, x_new)  # (m, S)
      c = np.dot(y_anom.T, y_anom)
      r = self.noise[channels]
      c.flat[:: channels.shape[0] + 1] += em1 * r
      innovation = y[channels] - hbar[channels]
      try:
        chol = np.linalg.cholesky(c)
      except np.linalg.LinAlgError:
        return self._update_serial(z, mean, hbar, y, channels)
      l_diag = chol.diagonal()
      alpha = 1.0 / (1.0 + np.sqrt(em1 * r) / l_diag)
      u = chol.T / l_diag[:, None]
      u -= self._eye_channels[: channels.shape[0], : channels.shape[0]]
      u *= alpha[:, None]
      u.flat[:: channels.shape[0] + 1] += 1.0
      # m x m inverses, then products: LAPACK's solve with S right-hand sides costs more here
      chol_inv = np.linalg.inv(chol)
      gain = np.dot(np.linalg.inv(u), (alpha / l_diag)[:, None] * chol_inv)
      x_new -= np.dot(np.dot(y_anom, gain), p)
      mean += np.dot(np.dot(np.dot(chol_inv, innovation), chol_inv), p)
    x_new += mean
    x_new[:, 0] = self._wrap(x_new[:, 0])
    self.ensemble = np.ascontiguousarray(x_new)

  def _update_serial(self, z, mean, hbar, y, channels) -> None:
    """The serial update channel by channel (`z`: the augmented anomalies, `mean`/`hbar`: the
    state's and the predictions' means)."""
    n = self.n_state
    zbar = np.concatenate([mean, hbar])
    r = self._noise_list
    em1 = self.n_members - 1
    for d in channels.tolist():  # at most D channels: bounded time
      hd = z[:, n + d].copy()
      s = float(hd @ hd) / em1 + r[d]
      k = np.dot(hd, z)
      k /= em1 * s
      zbar += k * (float(y[d]) - zbar[n + d])
      alpha = 1.0 / (1.0 + math.sqrt(r[d] / s))
      z -= np.multiply.outer(alpha * hd, k)
    x_new = z[:, :n]
    x_new += zbar[:n]
    x_new[:, 0] = self._wrap(x_new[:, 0])
    self.ensemble = np.ascontiguousarray(x_new)

  # -- lock and re-lock ------------------------------------------------------------------------

  def _setup_lock(self) -> None:
    """Constants of the lock monitor (``header["relock"]``; defaults for files without it).

    The filter is *locked* while the windowed mean of the normalised innovation squared of the
    observed channels (NIS, ``(y - mean)^2 / (spread + R)``; about 1 when the filter tracks)
    stays below ``innovation_threshold``, its mean phase velocity within the trained range
    (``velocity_range`` times the prior members' min and max), and no more than
    ``max_gap_strides`` strides pass without a valid sensor value or in one tick. Lost, the
    command is the safe command and, every half search window, the phase is searched: the IP
    prior mean's trajectory, at every phase of a grid and a few phase velocities, against the
    last ``search_strides`` of valid sensor values; the ensemble is re-seeded from the prior
    members around the best phase. Locked again after ``lock_window_strides`` of NIS below
    ``relock_threshold``. With ``observe_command``, the command is observed again only
    ``command_settle_strides`` after a re-lock (observed at once, the MPC's commands pulled the
    re-seeded members' phase off by 0.02-0.04 cycles for a stride; ``mpipjax.bench.relock``).
    """
    s = dict(RELOCK_DEFAULTS, **(self.header.get("relock") or {}))
    self.relock = bool(s["enabled"]) and self.cyclic
    self.innovation_threshold = float(s["innovation_threshold"])
    self.relock_threshold = float(s["relock_threshold"])
    v = self.initial_ensemble[:, 1]
    v_mean = float(np.mean(v)) if np.mean(v) > 0 else 1.0 / 100.0
    factor = float(s["velocity_range"])
    self.velocity_lo, self.velocity_hi = float(v.min()) / factor, float(v.max()) * factor
    self.stride_samples = 1.0 / v_mean
    ticks = self.stride_samples / self.dt_steps
    self.lock_window = max(3, int(round(float(s["lock_window_strides"]) * ticks)))
    # after a re-lock the command is observed again only once the re-seeded members have had a
    # stride of sensors: observed early, the MPC's own commands pulled the phase off
    self.command_settle = max(1, int(round(float(s["command_settle_strides"]) * ticks)))
    self.search_length = max(4, int(round(float(s["search_strides"]) * ticks)))
    self.max_gap = float(s["max_gap_strides"]) * self.stride_samples
    self.search_phases = int(s["search_phases"])
    self.reseed_spread = float(s["reseed_spread"])
    lo, hi = float(v.min()), float(v.max())
    self.search_velocities = np.linspace(lo, hi, 5) if hi > lo else np.array([lo])
    self.prior_mean_weights = self.prior_weights.mean(axis=0).reshape(self.n_channels, self.n_basis)
    grid = np.linspace(0.0, 1.0, 64, endpoint=False)
    traj = np.einsum("gb,edb->egd", self.basis.evaluate(grid), self._prior_weights_3d())
    self.search_scale = traj.var(axis=0).mean(axis=0) + traj.mean(axis=0).var(axis=0) + self.noise
    control = self.mean_control_weights @ self.basis.evaluate(grid).T  # (C, G)
    # the IP prior's control averaged over the stride: the trained passive offset
    self.safe_command = np.clip(control.mean(axis=1), self.command_lo, self.command_hi)
    self._buf_y = np.zeros((self.search_length, self.n_channels))
    self._buf_used = np.zeros((self.search_length, self.n_channels), bool)
    self._buf_time = np.zeros(self.search_length)

  def _prior_weights_3d(self):
    return self.prior_weights.reshape(-1, self.n_channels, self.n_basis)

  def _reset_lock(self) -> None:
    self.locked = True
    self.lock_reason = ""
    self.innovation = 0.0
    self._time = 0.0
    self._last_valid = 0.0
    self._buf_count = 0
    self._since_search = 0
    self._calm_ticks = 0
    self._searched = False
    self._seed_fits = False
    self._settled = math.inf  # ticks locked since the last re-lock (a fresh walk: settled)

  def _lose_lock(self, reason: str, stale: bool = False) -> None:
    """Unlocked for `reason`; `stale`: the buffered sensor values no longer line up with the
    walk (a time gap or an outage), so the search starts afresh on new ones."""
    if self.locked or stale:
      self._calm_ticks, self._searched, self._seed_fits = 0, False, False
    if self.locked:
      self.counters["lock_lost"] += 1
    if stale:
      self._buf_count = 0
    self.locked, self.lock_reason = False, reason

  def _watch_lock(self, y, used, dt: float, hx) -> None:
    """Before the update: the innovation of this tick (`hx`: the members' predictions), time
    gaps and outages."""
    if not self.relock:
      return
    self._time += min(dt, self.max_gap)  # past a gap the buffer restarts: no huge clock values
    sensors = used.copy()
    if self.observe_command:
      sensors[self.control_index] = False
    if dt > self.max_gap:
      self.counters["time_gaps"] += 1
      self._lose_lock("time gap", stale=True)
    if sensors.any():
      self._last_valid = self._time
      mean = np.add.reduce(hx, axis=0) / self.n_members
      u = float(np.mean(((y - mean) ** 2 / self.search_scale)[sensors]))
      u = min(u, 1e12) if math.isfinite(u) else 1e12
      self.innovation += (u - self.innovation) / self.lock_window
      i = self._buf_count % self.search_length
      self._buf_y[i], self._buf_used[i], self._buf_time[i] = y, sensors, self._time
      self._buf_count += 1
      self._since_search += 1  # new values since the last search
    elif self._time - self._last_valid > self.max_gap:
      self._lose_lock("outage", stale=True)
    if self.locked and self.innovation > self.innovation_threshold:
      self._lose_lock("innovation")

  def _check_lock(self) -> None:
    """After the update: the phase velocity; while unlocked, search and re-seed, or lock."""
    if not self.relock:
      return
    v = float(np.add.reduce(self.ensemble[:, 1]) / self.n_members)
    if self.locked and not (self.velocity_lo <= v <= self.velocity_hi):
      self._lose_lock("phase velocity")
    if self.locked:
      return
    self.counters["unlocked_ticks"] += 1
    full = self._buf_count >= self.search_length
    # the filter (or the last seed) is lost, or the last seed's window did not fit the walk
    retry = self.innovation > self.innovation_threshold or not self._seed_fits
    if full and (not self._searched or (retry and self._since_search >= self.search_length // 2)):
      phase, velocity, misfit = self._phase_search()
      self._reseed(phase, velocity)
      self._seed_fits = misfit < self.relock_threshold
      return
    if self._searched and self._seed_fits and self.innovation < self.relock_threshold:
      self._calm_ticks += 1
      if self._calm_ticks >= self.lock_window:
        self.locked, self.lock_reason = True, ""
        self.counters["relocked"] += 1
        self._settled = 0
    else:
      self._calm_ticks = 0

  def _phase_search(self) -> tuple[float, float, float]:
    """`(phase now, phase velocity, misfit)` of the IP prior mean that best explains the buffer
    (misfit: its mean squared residual over the channels' variance; stuck or garbage values
    fit no walk and give about 1 or more)."""
    n = self.search_length
    order = np.argsort(self._buf_time)  # the ring buffer in time order
    y, used, t = self._buf_y[order], self._buf_used[order], self._buf_time[order] - self._time
    g = np.arange(self.search_phases) / self.search_phases
    v = self.search_velocities
    phases = np.mod(g[:, None, None] + v[None, :, None] * t[None, None, :], 1.0)  # (G, V, n)
    feats = self.basis.evaluate(phases.reshape(-1))  # (G V n, B)
    pred = (feats @ self.prior_mean_weights.T).reshape(g.shape[0], v.shape[0], n, -1)
    with np.errstate(all="ignore"):
      r = np.where(used, (y - pred) ** 2 / self.search_scale, 0.0)
      cost = np.add.reduce(r.reshape(g.shape[0], v.shape[0], -1), axis=2)
    cost = np.where(np.isfinite(cost), cost, np.inf)
    gi, vi = np.unravel_index(int(np.argmin(cost)), cost.shape)
    misfit = float(cost[gi, vi]) / max(int(used.sum()), 1)
    return float(g[gi]), float(v[vi]), misfit

  def _reseed(self, phase: float, velocity: float) -> None:
    """The prior members around `phase`, their velocities scaled to `velocity`."""
    self.counters["relock_searches"] += 1
    x = self.initial_ensemble.copy()
    e = self.n_members
    spread = (np.arange(e) / max(e - 1, 1) - 0.5) * (2.0 * self.reseed_spread)
    x[:, 0] = np.mod(phase + spread, 1.0)
    v = x[:, 1]
    x[:, 1] = v * (velocity / float(np.mean(v))) if np.mean(v) > 0 else velocity
    self.ensemble = x
    self.phase = float(self._phase_mean(x[:, 0]))
    self.innovation = 0.0  # a fresh window for the seed
    self._searched, self._since_search, self._calm_ticks = True, 0, 0

  def diagnostics(self) -> dict:
    """The lock state after the last tick: `locked`, `reason` (why lost, "" when locked),
    `innovation` (windowed NIS), `phase`, `phase_spread` (circular sd, cycles),
    `phase_velocity` (per sample) and the counters."""
    ph = self.ensemble[:, 0]
    if self.cyclic:
      ang = 2 * np.pi * ph
      r = min(math.hypot(float(np.mean(np.sin(ang))), float(np.mean(np.cos(ang)))), 1.0)
      spread = math.sqrt(-2.0 * math.log(max(r, 1e-300))) / (2 * np.pi)
    else:
      spread = float(np.std(ph))
    return {
      "locked": self.locked,
      "reason": self.lock_reason,
      "innovation": self.innovation,
      "phase": self.phase,
      "phase_spread": spread,
      "phase_velocity": float(np.mean(self.ensemble[:, 1])),
      "counters": dict(self.counters),
    }

  # -- the tick --------------------------------------------------------------------------------

  def _full_observation(self, obs, mask):
    """Map `obs` onto `(y (D,), used (D,) bool)` under ``step``'s input contract.

    The observed channels are the only measurements: in the full form the other slots are
    ignored whatever they and the mask hold.
    """
    obs = _real_vector(obs, "obs")
    d, n_obs = self.n_channels, len(self.observed_index)
    if obs.shape[0] == n_obs:
      m = np.ones(n_obs, bool) if mask is None else _bool_vector(mask, n_obs)
      obs_observed = obs
    elif obs.shape[0] == d:
      if mask is None:
        raise ValueError(
          f"mask: required with the full form of obs ({d} values, all channels "
          f"{list(self.names)}): True where an observed channel's value is valid"
        )
      m = _bool_vector(mask, d)[self.observed_index]
      obs_observed = obs[self.observed_index]
    else:
      raise ValueError(
        f"obs: expected {n_obs} values (channels "
        f"{list(self.observed)}) or {d} (all channels {list(self.names)}) with a mask, got "
        f"{obs.shape[0]}"
      )
    y = np.zeros(d)
    used = np.zeros(d, bool)
    y[self.observed_index] = obs_observed
    used[self.observed_index] = m
    finite = np.isfinite(y)
    bad = used & ~finite
    self.counters["unobserved_nonfinite"] += int(bad.sum())
    used &= finite
    with np.errstate(invalid="ignore"):
      gated = used & ((y < self.sensor_lo) | (y > self.sensor_hi))
    self.counters["unobserved_gated"] += int(gated.sum())
    used &= ~gated
    y[~used] = 0.0
    return y, used

  def _tick_dt(self, dt_steps) -> float:
    """Samples since the last tick: ``None`` is the nominal ``dt_steps``; a non-finite or
    non-positive number is missing time (counted in ``dt_invalid``; the nominal step is
    predicted); anything but a real number is a ``ValueError``."""
    if dt_steps is None:
      return self.dt_steps
    if isinstance(dt_steps, np.ndarray) and dt_steps.shape == ():
      dt_steps = dt_steps[()]
    if isinstance(dt_steps, (bool, np.bool_)) or not isinstance(
      dt_steps, (int, float, np.integer, np.floating)
    ):
      raise ValueError(
        f"dt_steps: expected a real number of samples or None, got {type(dt_steps).__name__}"
      )
    dt = float(dt_steps)
    if not (math.isfinite(dt) and dt > 0):
      self.counters["dt_invalid"] += 1
      return self.dt_steps
    return dt

  def step(self, obs, mask=None, dt_steps: float | None = None) -> np.ndarray:
    """One control tick: filter on `obs`, solve the MPC, return the command.

    Input contract (anything else is a ``ValueError`` naming the argument):

    * `obs` is a 1-D vector of real numbers (ints or floats; no bools, strings, dates), either
      exactly one value per observed channel (``self.observed`` order), or one per model
      channel (``self.names``) together with a mask. The observed channels are the only
      measurements: in the full form the other slots are ignored whatever they hold.
    * `mask` holds booleans (a bool array or a list of bools), one per value of `obs`; `None`
      (all valid) only with the observed-channels form. Non-finite values count as missing
      either way.
    * `dt_steps` is a real number or `None`; a non-finite or non-positive value is missing
      time: counted in ``counters["dt_invalid"]``, the nominal step is predicted.

    Args:
      obs: sensor values (see above).
      mask: booleans, True where the value is valid.
      dt_steps: samples (at the demonstrations' rate) since the last tick; `None` uses
        ``sample_rate / control_rate`` from the file.

    Returns:
      `(C,)` command of the control channels (``self.control``), finite and within
      ``[command_lo, command_hi]``.
    """
    y, used = self._full_observation(obs, mask)
    # the device knows what it commanded last tick: a model command, beside a sensor value
    if self.locked:
      self._settled += 1
    if self.observe_command and self.locked and self._settled > self.command_settle and used.any():
      y[self.control_index] = self.last_command
      used[self.control_index] = True
    dt = self._tick_dt(dt_steps)
    self.counters["steps"] += 1
    with np.errstate(all="ignore"):
      self._predict(dt)
      hx = self._observe(self.ensemble)  # the members' predictions, for the monitor and update
      self._watch_lock(y, used, dt, hx)
      self._update(y, used, hx)
      if not np.isfinite(self.ensemble).all():
        self.counters["filter_resets"] += 1
        self.reset()
      self.phase = float(self._phase_mean(self.ensemble[:, 0]))
      self._check_lock()  # may re-seed the ensemble
      x = self.ensemble
      if not self.locked:  # lost: the documented safe command, no MPC on a lost state
        command = self.safe_command
      else:
        command = self._solve(x)
      if command is None or not np.isfinite(command).all():
        self.counters["mpc_fallbacks"] += 1
        command = self._ip_command(x)
        if not np.isfinite(command).all():
          command = self._mean_command(self.phase)
    clipped = _clip(command, self.command_lo, self.command_hi)
    if (clipped != command).any():
      self.counters["commands_clipped"] += 1
    if not np.isfinite(clipped).all():  # unreachable unless the file's bounds are broken
      clipped = np.where(np.isfinite(clipped), clipped, self.command_lo)
    self.last_command = clipped
    return clipped.copy()

  def _ip_command(self, x) -> np.ndarray:
    """The reactive IP's command: the members' mean control at their own phases (the fallback
    when the MPC fails; ``controllers.reactive_ip``)."""
    feats = self.basis.evaluate(x[:, 0])  # (E, B)
    w = x[:, 2:].reshape(x.shape[0], self.n_channels, self.n_basis)[:, self.control_index]
    return np.einsum("eb,ecb->c", feats, w) / x.shape[0]

  def _mean_command(self, phase: float) -> np.ndarray:
    """The IP prior's control at `phase` (the last resort)."""
    if not math.isfinite(phase):
      phase = 0.0
    return self.mean_control_weights @ self.basis.evaluate(phase)

  # -- MPC (mpipjax.mpc) -----------------------------------------------------------------------

  def _setup_mpc(self):
    """Everything of the MPC that does not depend on the observation."""
    a, m = self._a, self.header["mpc"]
    self.prediction_form = m["prediction"]
    if self.prediction_form not in ("conditional", "paper"):
      raise ValueError(f"mpc.prediction {self.prediction_form!r} is unknown to this runtime")
    if m["optimizer"] not in ("adam", "sgd", "fista"):
      raise ValueError(
        f"mpc.optimizer {m['optimizer']!r}: this runtime implements adam, sgd, fista"
      )
    self.n_candidates = int(m["n_candidates"])
    self.iterations = int(m["iterations"])
    self.optimizer = m["optimizer"]
    self.shrinkage, self.ridge = float(m["shrinkage"]), float(m["ridge"])
    self.prior_blend = float(m["prior_blend"])
    self.signal_horizon = float(m["signal_horizon"])
    self.control_horizon = float(m["control_horizon"])
    self.tiny_sqrt = float(m["covariance_epsilon"])
    self.iu = np.asarray(a["control_weight_index"], np.int64)
    self._iu_channel = self.iu // self.n_basis
    self.ix = np.asarray(a["other_weight_index"], np.int64)
    # the prior's share of the blended covariance, in the parts the MPC reads
    prior_cov = a["prior_weight_cov"]
    self._prior_cov_cols = self.prior_blend * prior_cov[:, self.iu]
    self._prior_cov_diag = self.prior_blend * prior_cov.diagonal()
    n_u = self.iu.shape[0]
    self.n_control_weights = n_u
    self.lower, self.upper = a["control_lo"], a["control_hi"]
    self.span = self.upper - self.lower
    # z = (v - lo) / span; a weight with lo == hi stays at lo (z = 0), as in the JAX solver.
    self._inv_span = np.where(self.span > 0, 1.0 / np.where(self.span > 0, self.span, 1.0), 0.0)
    self.prior_control = a["prior_control_mean"]
    self.random_starts = self.lower + self.span * a["random_unit_starts"]  # (K - S, U) or (0, U)
    coef = a["cost_coefficients"]  # alpha_l / s_l per built-in term
    names = tuple(self.header["cost"]["term_names"])
    c = dict(zip(names, coef.tolist()))
    self.coef_knee = c["knee_force_reduction"] - c["knee_force_increase"]
    self.coef_muscle = c["muscle_force_reduction"]
    self.coef_symmetry = c["ankle_symmetry"]
    self.coef_change = c["control_change"]
    self.coef_mahalanobis = c.get("control_mahalanobis", 0.0)
    if self.coef_mahalanobis != 0.0:  # (v - mu_c)^T P (v - mu_c): fixed, so formed once
      mu_c, prec = a["mahalanobis_mean"], a["mahalanobis_precision"]
      self._mahal_h = self.coef_mahalanobis * prec
      self._mahal_g = -self._mahal_h @ mu_c
      self._mahal_c = float(mu_c @ self._mahal_h @ mu_c)
    ch = self.header["cost"]["channels"]
    self.knee_ch = np.asarray(ch["knee"], np.int64)
    self.muscle_ch = np.asarray(ch["muscle"], np.int64)
    self.pros_ch, self.intact_ch = ch["prosthesis_ankle"], ch["intact_ankle"]
    self.symmetry_shift = float(self.header["cost"]["symmetry_shift"])
    if self.pros_ch is None or self.intact_ch is None:
      self.coef_symmetry = 0.0
    self.quad_x01, self.quad_w01 = a["quadrature_x01"], a["quadrature_w01"]
    self.eye_control = np.eye(len(self.control_index))
    # Per-iteration constants of the optimiser (learning rates computed by JAX at freeze time),
    # as Python floats: scalar operands are the cheapest on tiny arrays.
    rates = a["learning_rates"]
    self._rates = rates.tolist()
    if self.optimizer == "adam":
      b1, b2 = float(m["adam_b1"]), float(m["adam_b2"])
      self.adam_b1, self.adam_b2 = b1, b2
      eps, eps_root = float(m["adam_eps"]), float(m["adam_eps_root"])
      k = np.arange(1, self.iterations + 1, dtype=np.float64)
      c1 = (1.0 - b1) / (1.0 - b1**k)
      c2 = (1.0 - b2) / (1.0 - b2**k)
      self._adam_a = (rates * c1 / np.sqrt(c2)).tolist()
      self._adam_er = (eps_root / c2).tolist()
      self._adam_eps_k = (eps / np.sqrt(c2)).tolist()
    if self.optimizer == "fista":
      self.polish_steps = int(m["fista_polish_steps"])
      self.power_steps = int(m["fista_power_steps"])
      self.power_margin = float(m["fista_power_margin"])
      k = np.arange(n_u, dtype=np.float64)
      self._power_start = 1.0 + 0.5 * np.cos(k * 2.3)
      self._free = self.span > 0
      self._tiny = float(np.finfo(np.float64).tiny)
      self._eps = float(np.finfo(np.float64).eps)
      # FISTA's momentum after j iterations without a restart: t_0 = 1, t_{j+1} from t_j
      t, self._momentum = 1.0, np.empty(self.iterations + 1)
      for j in range(self.iterations + 1):
        t_next = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
        self._momentum[j] = (t - 1.0) / t_next
        t = t_next
    self._gain = np.zeros((self.n_state - 2, n_u))
    self._gain[self.iu] = np.eye(n_u)
    self._eye_u = np.eye(n_u)
    contiguous = n_u > 0 and np.array_equal(self.iu, np.arange(self.iu[0], self.iu[0] + n_u))
    self._iu_slice = (int(self.iu[0]), int(self.iu[0]) + n_u) if contiguous else None

  def _posterior(self, w):
    """`mpc.shrunk_posterior_columns`: the sample mean and the control columns `(W, U)` of the
    blended, shrunk covariance of the weights (the only part the predictive map reads)."""
    e = w.shape[0]
    mean = np.add.reduce(w, axis=0) / e
    a = w - mean
    iu = self.iu
    cols = np.dot(a.T, a[:, iu])
    cols /= e - 1
    d = np.add.reduce(a * a, axis=0)
    d /= e - 1
    if self.prior_blend != 0.0:
      cols *= 1 - self.prior_blend
      cols += self._prior_cov_cols
      d *= 1 - self.prior_blend
      d += self._prior_cov_diag
    per_channel = np.add.reduce(d.reshape(-1, self.n_basis), axis=1) / self.n_basis
    cols *= 1 - self.shrinkage
    diag = self.shrinkage * d[iu] + self.ridge * per_channel[self._iu_channel] + self.tiny_sqrt
    n_u = iu.shape[0]
    block = cols[iu]
    block.flat[:: n_u + 1] += diag
    block += block.T
    block *= 0.5
    cols[iu] = block
    return mean, cols

  def _predictive_map(self, mean, cols):
    """`mpc.predictive_map`: `w(v) = offset + gain v` from the control columns `cols = cov[:, iu]`."""
    if self._iu_slice is not None:  # one contiguous block of control weights: plain slices
      lo, hi = self._iu_slice
      if self.prediction_form == "conditional":  # cols B^{-1} (B symmetric: = solve(B, cols^T)^T)
        gain = np.dot(cols, np.linalg.inv(cols[lo:hi]))
        offset = mean - gain @ mean[lo:hi]
      else:
        gain, offset = cols.copy(), np.zeros(mean.shape[0])
      offset[lo:hi] = 0.0
      gain[lo:hi] = self._eye_u
      return offset, gain
    iu, ix = self.iu, self.ix
    s_xu = cols[ix]
    if self.prediction_form == "conditional":
      b_x = np.linalg.solve(cols[iu], s_xu.T).T
      a_x = mean[ix] - b_x @ mean[iu]
    else:
      b_x, a_x = s_xu, np.zeros(ix.shape[0])
    offset = np.zeros(mean.shape[0])
    offset[ix] = a_x
    gain = self._gain.copy()
    gain[ix] = b_x
    return offset, gain

  def _horizon_nodes(self, phase):
    b = phase + self.signal_horizon
    end1 = min(b, 1.0)
    end2 = max(b - 1.0, 0.0) if self.cyclic else 0.0
    len1 = max(end1 - phase, 0.0)
    nodes = np.concatenate([phase + len1 * self.quad_x01, end2 * self.quad_x01])
    weights = np.concatenate([len1 * self.quad_w01, end2 * self.quad_w01])
    return nodes, weights

  def _quadratic(self, phase, offset, gain, mu_u):
    """The weighted cost `v^T H v + 2 g^T v + c` (``costs.quadratic_terms`` summed)."""
    d, b = self.n_channels, self.n_basis
    n_u = gain.shape[1]
    offs, gains = offset.reshape(d, b), gain.reshape(d, b, n_u)
    h = np.zeros((n_u, n_u))
    g = np.zeros(n_u)
    c = 0.0
    gram_x = None
    if self.coef_knee != 0.0 or self.coef_muscle != 0.0:
      gram_x = self.basis.horizon_gram(phase, self.signal_horizon, self.cyclic)
      for coef, idx in ((self.coef_knee, self.knee_ch), (self.coef_muscle, self.muscle_ch)):
        if coef == 0.0 or idx.shape[0] == 0:
          continue
        hess = np.zeros((n_u, n_u))
        for ch in idx.tolist():  # sum_c (a_c + B_c v)^T G (a_c + B_c v)
          o, gn = offs[ch], gains[ch]
          g_gain = gram_x @ gn  # (B, U)
          hess += gn.T @ g_gain
          g += coef * (o @ g_gain)
          c += coef * float(o @ gram_x @ o)
        h += coef * 0.5 * (hess + hess.T)
    if self.coef_change != 0.0:
      if gram_x is not None and self.control_horizon == self.signal_horizon:
        gram_u = gram_x
      else:
        gram_u = self.basis.horizon_gram(phase, self.control_horizon, self.cyclic)
      h_u = gram_u if self.eye_control.shape[0] == 1 else np.kron(self.eye_control, gram_u)
      h += self.coef_change * h_u
      g += self.coef_change * (-h_u @ mu_u)
      c += self.coef_change * float(mu_u @ h_u @ mu_u)
    if self.coef_mahalanobis != 0.0:
      h += self._mahal_h
      g += self._mahal_g
      c += self._mahal_c
    if self.coef_symmetry != 0.0:
      nodes, w = self._horizon_nodes(phase)
      p = nodes + self.symmetry_shift
      shifted = np.mod(p, 1.0) if self.cyclic else np.clip(p, 0.0, 1.0)
      f_p, f_i = self.basis.evaluate(nodes), self.basis.evaluate(shifted)
      dg = f_p @ gains[self.pros_ch] - f_i @ gains[self.intact_ch]
      do = f_p @ offs[self.pros_ch] - f_i @ offs[self.intact_ch]
      h += self.coef_symmetry * ((dg * w[:, None]).T @ dg)
      g += self.coef_symmetry * ((w * do) @ dg)
      c += self.coef_symmetry * float(np.sum(w * do**2))
    return h, g, c

  def _solve(self, x):
    """`mpc.solve`: prepare the problem, projected gradient from K starts, best candidate."""
    phase = self.phase
    w = x[:, 2:]
    mean, cols = self._posterior(w)
    offset, gain = self._predictive_map(mean, cols)
    mu_u = mean[self.iu]
    h, g, c = self._quadratic(phase, offset, gain, mu_u)
    lo, hi = self.lower, self.upper
    starts = np.concatenate(
      [mu_u[None], self.prior_control[None], w[:, self.iu], self.random_starts]
    )[: self.n_candidates]
    starts = np.minimum(np.maximum(starts, lo), hi)
    v = self._fista(starts, h, g) if self.optimizer == "fista" else self._iterate(starts, h, g)
    costs = np.add.reduce((v @ h) * v, axis=1) + 2 * (v @ g) + c
    finite = np.isfinite(costs)
    if not finite.any():
      return None
    best = int(np.argmin(np.where(finite, costs, np.inf)))
    v_best = v[best].reshape(len(self.control_index), self.n_basis)
    f = self.basis.evaluate(phase)
    command = v_best @ f
    flo = f * lo.reshape(v_best.shape)
    fhi = f * hi.reshape(v_best.shape)
    self.last_control_weights = v[best]
    self.last_cost = float(costs[best])
    return _clip(command, np.minimum(flo, fhi).sum(-1), np.maximum(flo, fhi).sum(-1))

  def _iterate(self, v, h, g):
    """Fixed-iteration projected gradient (optax Adam / SGD, then projection_box), all K at once.

    Runs in the box-normalised coordinates `z = (v - lo) / (hi - lo)` the JAX solver takes its
    steps in (`grad_z = span * grad_v`, the box becomes `[0, 1]`), with the algebra rearranged
    so that each iteration is a dozen contiguous array operations:

        m~ = g + b1 m~,  n~ = g^2 + b2 n~          (optax's moments over (1 - b))
        z <- clip(z - a_k m~ / (sqrt(n~ + er_k) + eps_k), 0, 1)
        a_k = rate_k c1_k / sqrt(c2_k),  er_k = eps_root / c2_k,  eps_k = eps / sqrt(c2_k)

    with `c1_k = (1 - b1) / (1 - b1^k)`, `c2_k = (1 - b2) / (1 - b2^k)`: the same iterates as
    optax up to rounding. The gradient's constant is carried by a column of ones appended to `z`
    (its row of the augmented matrix is the constant, its column zero), so it costs no extra
    operation and the ones column never moves.
    """
    lo, span = self.lower, self.span
    k_count, n_u = v.shape
    z = np.ones((k_count, n_u + 1))
    z[:, :n_u] = (v - lo) * self._inv_span
    hz = np.zeros((n_u + 1, n_u + 1))
    hz[:n_u, :n_u] = 2.0 * span[:, None] * h * span[None, :]
    hz[n_u, :n_u] = 2.0 * span * (h @ lo + g)
    dot, add, mul, sub, div, sqrt = np.dot, np.add, np.multiply, np.subtract, np.divide, np.sqrt
    clip = _clip
    if self.optimizer == "adam":
      # Both moments in one array: rows [m~; n~], updated with rows [g; g^2] in two operations.
      moments = np.zeros((2 * k_count, n_u + 1))
      grads = np.empty_like(moments)
      decay = np.empty_like(moments)
      decay[:k_count], decay[k_count:] = self.adam_b1, self.adam_b2
      m, n = moments[:k_count], moments[k_count:]
      grad, grad2 = grads[:k_count], grads[k_count:]
      tmp = np.empty_like(z)
      a_k, er_k, eps_k = self._adam_a, self._adam_er, self._adam_eps_k
      for k in range(self.iterations):
        dot(z, hz, out=grad)
        mul(grad, grad, out=grad2)
        mul(moments, decay, out=moments)
        add(moments, grads, out=moments)
        add(n, er_k[k], out=tmp)
        sqrt(tmp, out=tmp)
        add(tmp, eps_k[k], out=tmp)
        div(m, tmp, out=tmp)
        mul(tmp, a_k[k], out=tmp)
        sub(z, tmp, out=z)
        clip(z, 0.0, 1.0, out=z)
    else:
      grad = np.empty_like(z)
      rates = self._rates
      for k in range(self.iterations):
        dot(z, hz, out=grad)
        mul(grad, rates[k], out=grad)
        sub(z, grad, out=z)
        clip(z, 0.0, 1.0, out=z)
    return lo + span * z[:, :n_u]

  # -- the accelerated projected gradient (mpc.scale_box_qp, box_qp_fista, box_qp_polish) -----

  def _scaled(self, h, g):
    """``mpc.scale_box_qp``: `(A, b, ub, scale)` of the Jacobi-scaled, box-normalised QP."""
    lo, span = self.lower, self.span
    h = 0.5 * (h + h.T)
    hz = span[:, None] * h * span[None, :]
    gz = span * (h @ lo + g)
    d = hz.diagonal().copy()
    top = max(float(np.max(np.abs(d))), self._tiny)
    d = np.where(d > self._eps * top, d, top)
    r = 1.0 / np.sqrt(d)
    a = r[:, None] * hz * r[None, :]
    a = 0.5 * (a + a.T)
    x = self._power_start
    gershgorin = float(np.max(np.add.reduce(np.abs(a), axis=1)))
    if self.power_steps:  # x = a^steps x0 up to scale: binary powers of `a`, not steps matvecs
      # |a^k| <= gershgorin^k; >= 1 entrywise somewhere (a's largest diagonal is +-1): rescaled
      # only where the powers could overflow or lose range
      rescale = not (self.power_steps * math.log(max(gershgorin, 1.0)) < 600.0)
      x = self._matrix_power(a, self.power_steps, rescale) @ x
      x = x / max(float(np.max(np.abs(x))), self._tiny)
    y = a @ x
    rayleigh = math.sqrt(max(float(y @ y), self._tiny) / max(float(x @ x), self._tiny))
    lam = max(min(self.power_margin * rayleigh, gershgorin), self._tiny)
    ub = np.where(self._free, np.sqrt(d), 0.0)
    return a / lam, r * gz / lam, ub, span * r

  def _matrix_power(self, a, k: int, rescale: bool = True):
    """`a^k` up to a positive scale, by binary powers; with `rescale` every product is divided by
    its largest entry (no overflow), else the caller has bounded `|a|^k`.

    The power iteration's direction `a^k x0` (``mpc._spectral_radius`` normalises every step;
    the direction, and so the Rayleigh quotient, is the same to rounding) in log2(k) products."""
    result, base = None, a
    while True:
      if k & 1:
        result = base if result is None else result @ base
        if rescale:
          result = result / max(float(np.max(np.abs(result))), self._tiny)
      k >>= 1
      if not k:
        return result
      base = base @ base
      if rescale:
        base = base / max(float(np.max(np.abs(base))), self._tiny)

  def _fista(self, v, h, g):
    """FISTA with adaptive restart from all K starts at once, then the Newton polish of the best
    candidate (``mpc.box_qp_fista`` / ``box_qp_polish``, the same arithmetic).

    The momentum `(t - 1) / t'` depends only on the iterations since a candidate's last restart,
    so it is a table (``_momentum``) indexed by a counter; the gradient's constant rides on a
    column of ones (``z @ [[A], [b]] = w A + b``)."""
    a, b, ub, scale = self._scaled(h, g)
    lo, hi = self.lower, self.upper
    k_count, n_u = v.shape
    x = np.where(self._free, (v - lo) / np.where(self._free, scale, 1.0), 0.0)
    x = _clip(x, 0.0, ub)
    z = np.ones((k_count, n_u + 1))
    z[:, :n_u] = x
    w = z[:, :n_u]
    az = np.empty((n_u + 1, n_u))
    az[:n_u], az[n_u] = a, b  # a is symmetric: w a = (a w)^T per row
    momentum = self._momentum
    since = np.zeros(k_count, np.int64)
    dot, sub, mul, add, clip, reduce = (
      np.dot,
      np.subtract,
      np.multiply,
      np.add,
      _clip,
      np.add.reduce,
    )
    x_new = np.empty_like(x)
    step = np.empty_like(x)
    for _ in range(self.iterations):
      dot(z, az, out=x_new)
      sub(w, x_new, out=x_new)
      clip(x_new, 0.0, ub, out=x_new)
      sub(x_new, x, out=step)  # x_new - x
      sub(w, x_new, out=w)  # w - x_new
      keep = reduce(mul(w, step, out=w), axis=1) <= 0  # no restart
      mom = momentum[since]
      mom *= keep
      since += 1
      since *= keep
      mul(step, mom[:, None], out=w)
      add(w, x_new, out=w)
      x, x_new = x_new, x
    costs = np.add.reduce(x * (x @ a + 2 * b), axis=1)
    lead = int(np.argmin(np.where(np.isfinite(costs), costs, np.inf)))
    x[lead] = self._polish(a, b, ub, x[lead])
    return np.minimum(np.maximum(lo + scale * x, lo), hi)

  def _face_solve(self, m, rhs):
    """``mpc._face_solve``: `m^{-1} rhs`. A positive-definite `m` (every convex face) by LAPACK
    (the same solution, to rounding, in two calls instead of a Python loop); otherwise the same Gauss-Jordan
    elimination without pivoting as the JAX solver, whose meaningless result on an indefinite
    face the cost test then judges alike."""
    try:
      np.linalg.cholesky(m)  # the test of definiteness
    except np.linalg.LinAlgError:
      pass
    else:
      return np.linalg.solve(m, rhs)
    n = m.shape[0]
    aug = np.empty((n, n + 1))
    aug[:, :n], aug[:, n] = m, rhs
    for k in range(n):
      pivot = aug[k, k]
      row = aug[k] / (pivot if pivot > self._tiny else 1.0)
      col = aug[:, k].copy()
      col[k] = 0.0
      aug -= np.multiply.outer(col, row)
      aug[k] = row
    return aug[:, n]

  def _polish(self, a, b, ub, y):
    """``mpc.box_qp_polish``: active-set Newton steps from `y`."""
    n = y.shape[0]
    cost = lambda y: float(y @ (a @ y + 2 * b))
    landed = None  # the free set of the last step, where it landed on its face's minimiser
    for _ in range(self.polish_steps):
      grad = a @ y + b
      free = self._free & ~(((y <= 0) & (grad > 0)) | ((y >= ub) & (grad < 0)))
      if landed is not None and np.array_equal(free, landed):
        break  # at that face's minimiser, with the same face: the next steps move by rounding
      held = np.where(free, 0.0, y)
      m = np.where(free[:, None] & free[None, :], a, 0.0)
      m.flat[:: n + 1] += np.where(free, 0.0, 1.0)
      rhs = np.where(free, -(b + a @ held), y)
      face = self._face_solve(m, rhs)
      d = face - y
      dist = np.where(d > 0, ub - y, -y)
      moving = d != 0
      room = np.where(moving, dist / np.where(moving, d, 1.0), 1.0)
      step = min(max(float(np.min(room)), 0.0), 1.0)
      before, full = y, y + d
      landed = None
      for i, y_new in enumerate((_clip(full, 0.0, ub), _clip(y + step * d, 0.0, ub))):
        if cost(y_new) < cost(y):
          y = y_new
          if i == 0 and np.array_equal(y_new, full):
            landed = free
      if y is before:  # a fixed point: every later step would repeat this one
        break
    return y
