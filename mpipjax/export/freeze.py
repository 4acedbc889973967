"""Freeze a trained MPIP controller into arrays and a JSON header for the NumPy runtime.

``freeze`` evaluates, with JAX and once, everything the device needs that does not depend on the
observations: the initial (prior) ensemble, the observation noise, the control-weight box, the
cost coefficients, the learning-rate schedule, the random candidate starts of the MPC (in
box-normalised coordinates), quadrature nodes, the trained command range and the sensor gates.
``FrozenController.save`` writes them with ``runtime.write`` (a versioned ``.npz``, no pickle,
SHA-256 of every array and of the header); ``mpipjax.export.runtime.DeviceController.load`` reads them
back without JAX.

The runtime reproduces the JAX controller exactly when the JAX side uses the same settings:
the deterministic square-root update (``FilterConfig(update="sqrt")``), no process noise in the
predict (``phase_process_noise = 0``), and the same MPC keys (see ``keys``).
"""

from __future__ import annotations

import datetime
import importlib.metadata
import math
from collections.abc import Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import basis as basis_lib
from mpipjax import controllers as controllers_lib
from mpipjax import costs as costs_lib
from mpipjax import enkf
from mpipjax import mpc as mpc_lib
from mpipjax.export import runtime
from mpipjax.primitives import IPModel

RUNTIME_OPTIMIZERS = ("adam", "sgd", "fista")
# Phase grid of the trained command range and the sensor gates.
_RANGE_GRID = 501


class FrozenController(NamedTuple):
  """A controller as arrays plus a JSON-able header (what ``save`` writes).

  Attributes:
    header: channels, units, groups, rates, bounds, settings (checksums are added on save).
    arrays: name -> NumPy array.
  """

  header: dict
  arrays: dict

  def save(self, path) -> str:
    """Write the versioned `.npz` (no pickle). Returns `path`."""
    runtime.write(path, self.header, self.arrays)
    return str(path)

  def controller(self) -> runtime.DeviceController:
    """The NumPy runtime controller of these arrays, in this process (no file)."""
    return runtime.DeviceController(self.header, {k: np.asarray(v) for k, v in self.arrays.items()})


def keys(key: jax.Array):
  """`(init_key, mpc_key)`: the filter's initial-ensemble key and the MPC's random-start key.

  The frozen controller uses the same random starts at every tick; a JAX controller that matches
  it passes `mpc_key` to ``mpc.solve`` at every tick.
  """
  init_key, mpc_key = jax.random.split(key)
  return init_key, mpc_key


def channel_ranges(model: IPModel, grid: int = _RANGE_GRID):
  """Per-channel min and max over the demonstrations' fitted trajectories, `(D,)` each."""
  phi = jnp.linspace(0.0, 1.0, grid, dtype=model.weight_mean.dtype)
  traj: jax.Array | np.ndarray = jax.vmap(lambda w: model.trajectory(w, phi))(model.demo_weights)
  traj = np.asarray(traj, np.float64)  # (N, G, D)
  return traj.min(axis=(0, 1)), traj.max(axis=(0, 1))


def _json_float(x) -> float:
  x = float(x)
  if not math.isfinite(x):
    raise ValueError(f"expected a finite number, got {x}")
  return x


def freeze(
  model: IPModel,
  filter_config: enkf.FilterConfig = enkf.FilterConfig(update="sqrt"),
  filter_params: enkf.FilterParams | None = None,
  mpc_config: mpc_lib.MPCConfig = mpc_lib.MPCConfig(),
  mpc_params: mpc_lib.MPCParams | None = None,
  cost: Mapping[str, float] | None = None,
  *,
  key: jax.Array | None = None,
  observed=None,
  control_rate: float | None = None,
  sensor_gate: float = 5.0,
  command_margin: float = 0.0,
  observe_command: bool = False,
  metadata: Mapping | None = None,
  relock: bool = True,
) -> FrozenController:
  """Freeze a model plus filter and MPC settings for the NumPy runtime.

  Args:
    model: the fitted IP.
    filter_config: must use ``update="sqrt"`` (the runtime is deterministic).
    filter_params: filter params (default ``enkf.default_params(model, phase_process_noise=0)``);
      ``phase_process_noise`` must be 0 (the runtime's predict samples nothing).
    mpc_config: the static MPC settings; optimiser "adam", "sgd" or "fista"; user cost terms
      must have zero weight (the runtime has only the built-in, closed-form terms); no trust
      region (the runtime has no ellipsoid projection).
    mpc_params: traced MPC numbers; default ``mpc.default_params(model, mpc_config, cost)``.
    cost: `{term: weight}`, used only when `mpc_params` is None.
    key: PRNG key; ``keys(key)`` gives the initial-ensemble and MPC keys. Default `PRNGKey(0)`.
    observed: channel names the device reads (default: the model's "observed" group).
    control_rate: ticks per second on the device (default: the demonstrations' sample rate).
    sensor_gate: a sensor value further than this many trained ranges outside the trained
      range is treated as unobserved (`inf` disables the gate).
    command_margin: the command range is the trained range (``controllers.command_bounds``)
      widened by this fraction of it.
    observe_command: feed the previous command to the filter as the control channel's
      observation (``controllers.ControllerConfig.observe_command``).
    metadata: JSON-able notes stored in the header (e.g. the checkpoint it came from).
    relock: the runtime watches its lock on the gait and re-locks by itself, with the safe
      command while unlocked (``runtime.RELOCK_DEFAULTS``, ``DeviceController._setup_lock``).

  Returns:
    ``FrozenController``.

  Raises:
    ValueError: settings the runtime cannot reproduce, naming the argument.
  """
  if not isinstance(model, IPModel):
    raise ValueError(f"model: expected an IPModel, got {type(model).__name__}")
  if filter_config.update != "sqrt":
    raise ValueError(
      f"filter_config.update: the device runtime uses the deterministic 'sqrt' "
      f"update, got {filter_config.update!r}"
    )
  if filter_params is None:
    filter_params = enkf.default_params(model, phase_process_noise=0.0)
  if float(filter_params.phase_process_noise) != 0.0:
    raise ValueError(
      f"filter_params.phase_process_noise: the device runtime's predict is "
      f"deterministic; freeze with 0 (got {float(filter_params.phase_process_noise)})"
    )
  if mpc_config.optimizer not in RUNTIME_OPTIMIZERS:
    raise ValueError(
      f"mpc_config.optimizer: the runtime implements {RUNTIME_OPTIMIZERS}, got "
      f"{mpc_config.optimizer!r}"
    )
  if mpc_config.control_subspace:
    raise ValueError(
      f"mpc_config.control_subspace: the device runtime moves the control weights "
      f"freely in their box (0); got {mpc_config.control_subspace}"
    )
  if getattr(mpc_config, "use_trust_region", False):
    raise ValueError(
      "mpc_config.trust_region: the device runtime has no trust region on the control "
      "weights; freeze with mpc.trust_region = 0"
    )
  if mpc_params is None:
    mpc_params = mpc_lib.default_params(model, mpc_config, cost)
  mpc_lib.validate(model, mpc_config, mpc_params)
  layout = model.layout
  names = mpc_config.cost.term_names
  weights = np.asarray(mpc_params.cost_weights, np.float64)
  scales = np.asarray(mpc_params.term_scales, np.float64)
  for name, w in zip(names, weights):
    if name not in costs_lib.BUILTIN_TERMS and w != 0.0:
      raise ValueError(
        f"mpc_params.cost_weights: user term {name!r} has weight {w}; the device "
        f"runtime has only the built-in terms {list(costs_lib.BUILTIN_TERMS)}"
      )
  if not (sensor_gate > 0):
    raise ValueError(f"sensor_gate: expected a positive number (or inf), got {sensor_gate!r}")
  if not (math.isfinite(command_margin) and command_margin >= 0):
    raise ValueError(f"command_margin: expected a finite number >= 0, got {command_margin!r}")
  control_rate = layout.sample_rate if control_rate is None else float(control_rate)
  if not (math.isfinite(control_rate) and control_rate > 0):
    raise ValueError(f"control_rate: expected a positive number of Hz, got {control_rate!r}")

  if observed is None or len(observed) == 0:
    observed = tuple(layout.names[i] for i in layout.channels("observed"))
  observed_index = np.asarray([layout.index(n) for n in observed], np.int32)
  if len(set(observed_index.tolist())) != len(observed_index):
    raise ValueError(f"observed: duplicate channel in {list(observed)}")
  ch = costs_lib.resolve(mpc_config.cost, layout)
  iu = layout.weight_indices(ch.control)
  ix = np.setdiff1d(np.arange(layout.n_weights), iu).astype(np.int32)

  key = jax.random.PRNGKey(0) if key is None else key
  init_key, mpc_key = keys(key)
  state = enkf.init(model, filter_config, filter_params, init_key)
  dtype = model.weight_mean.dtype
  lo_u, hi_u = model.weight_lo[iu], model.weight_hi[iu]
  n_members = state.ensemble.shape[0]
  n_rand = max(mpc_config.n_candidates - (2 + n_members), 0)
  unit_starts = jax.random.uniform(mpc_key, (n_rand, iu.shape[0]), lo_u.dtype)
  n_iter = mpc_config.iterations
  frac = jnp.arange(n_iter, dtype=dtype) / max(n_iter - 1, 1)
  rates = mpc_params.learning_rate * mpc_params.final_learning_rate**frac

  # The Mahalanobis term's prior (it depends on the model and traced numbers only).
  mahal_mean, mahal_precision = costs_lib.control_prior(
    model, iu, mpc_params.mahalanobis_floor, mpc_params.mahalanobis_ridge
  )

  quad_x, quad_w = basis_lib.composite_gauss_legendre(  # costs.horizon_nodes
    mpc_config.quadrature_order, mpc_config.quadrature_panels
  )
  gl_x, gl_w = basis_lib.composite_gauss_legendre(  # the von Mises integrals
    basis_lib._GL_ORDER, basis_lib._GL_PANELS
  )

  ch_lo, ch_hi = channel_ranges(model)
  span = ch_hi - ch_lo
  sensor_lo, sensor_hi = ch_lo - sensor_gate * span, ch_hi + sensor_gate * span
  cidx = np.asarray(ch.control)
  # The controllers' own trained command range, so that clipping matches them.
  cmd_lo, cmd_hi = (
    np.asarray(b, np.float64) for b in controllers_lib.command_bounds(model, tuple(ch.control))
  )
  command_lo = cmd_lo - command_margin * (cmd_hi - cmd_lo)
  command_hi = cmd_hi + command_margin * (cmd_hi - cmd_lo)
  mean_control = np.asarray(model.weight_mean, np.float64).reshape(
    layout.n_channels, layout.n_basis
  )[cidx]

  f64 = lambda x: np.asarray(x, np.float64)
  arrays = {
    "basis_centers": f64(model.basis.centers),
    "basis_width": f64(model.basis.width),
    "gl_x01": f64(gl_x),
    "gl_w01": f64(gl_w),
    "legendre_coeffs": basis_lib._legendre_coeffs(layout.n_basis).astype(np.float64),
    "observed_index": observed_index,
    "control_index": cidx.astype(np.int32),
    "initial_ensemble": f64(state.ensemble),
    "prior_weights": f64(state.prior_weights),
    "observation_noise": f64(filter_params.noise_scale * filter_params.observation_noise),
    "sensor_lo": f64(np.where(np.isfinite(sensor_lo), sensor_lo, -np.inf)),
    "sensor_hi": f64(np.where(np.isfinite(sensor_hi), sensor_hi, np.inf)),
    "command_lo": f64(command_lo),
    "command_hi": f64(command_hi),
    "mean_control_weights": mean_control,
    "control_weight_index": iu.astype(np.int32),
    "other_weight_index": ix,
    "control_lo": f64(lo_u),
    "control_hi": f64(hi_u),
    "prior_control_mean": f64(model.weight_mean[iu]),
    "prior_weight_cov": f64(model.weight_cov),
    "mahalanobis_mean": f64(mahal_mean),
    "mahalanobis_precision": f64(mahal_precision),
    "random_unit_starts": f64(unit_starts),
    "cost_coefficients": weights / scales,
    "learning_rates": f64(rates),
    "quadrature_x01": quad_x,
    "quadrature_w01": quad_w,
  }
  header = {
    "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    "mpipjax_version": _version("mpipjax"),
    "jax_version": jax.__version__,
    "frozen_dtype": str(dtype),
    "channels": {
      "names": list(layout.names),
      "groups": list(layout.groups),
      "units": list(layout.units),
    },
    "observed": list(observed),
    "control": [layout.names[i] for i in cidx],
    "rates": {
      "sample_rate": _json_float(layout.sample_rate),
      "control_rate": _json_float(control_rate),
    },
    "n_basis": int(layout.n_basis),
    "cyclic": bool(layout.cyclic),
    "basis_kind": model.basis.kind,
    "bounds": {
      "command_lo": command_lo.tolist(),
      "command_hi": command_hi.tolist(),
      "command_units": [layout.units[i] for i in cidx],
      "control_weight_lo": f64(lo_u).tolist(),
      "control_weight_hi": f64(hi_u).tolist(),
    },
    "filter": {
      "ensemble_size": int(n_members),
      "init": filter_config.init,
      "update": filter_config.update,
      "noise_scale": _json_float(filter_params.noise_scale),
      "phase_process_noise": 0.0,
      "initial_phase_mean": _json_float(filter_params.initial_phase_mean),
      "initial_phase_std": _json_float(filter_params.initial_phase_std),
      "phase_velocity_std_scale": _json_float(filter_params.phase_velocity_std_scale),
      "wrap_pull": _json_float(filter_params.wrap_pull),
      "observe_command": bool(observe_command),
    },
    "mpc": {
      "prediction": mpc_config.prediction,
      "n_candidates": int(mpc_config.n_candidates),
      "iterations": int(n_iter),
      "optimizer": mpc_config.optimizer,
      "adam_b1": 0.9,
      "adam_b2": 0.999,
      "adam_eps": 1e-8,
      "adam_eps_root": mpc_lib._EPS_ROOT,
      "fista_polish_steps": int(mpc_lib._POLISH_STEPS),
      "fista_power_steps": int(mpc_lib._POWER_STEPS),
      "fista_power_margin": float(mpc_lib._POWER_MARGIN),
      "signal_horizon": _json_float(mpc_params.signal_horizon),
      "control_horizon": _json_float(mpc_params.control_horizon),
      "learning_rate": _json_float(mpc_params.learning_rate),
      "final_learning_rate": _json_float(mpc_params.final_learning_rate),
      "shrinkage": _json_float(mpc_params.shrinkage),
      "ridge": _json_float(mpc_params.ridge),
      "prior_blend": _json_float(mpc_params.prior_blend),
      "covariance_epsilon": float(np.sqrt(np.finfo(np.dtype(dtype)).tiny)),
      "quadrature_order": int(mpc_config.quadrature_order),
      "quadrature_panels": int(mpc_config.quadrature_panels),
      "random_starts": int(n_rand),
    },
    "cost": {
      "term_names": list(names),
      "weights": weights.tolist(),
      "scales": scales.tolist(),
      "channels": {
        "knee": list(ch.knee),
        "muscle": list(ch.muscle),
        "prosthesis_ankle": ch.prosthesis_ankle,
        "intact_ankle": ch.intact_ankle,
        "control": list(ch.control),
      },
      "symmetry_shift": _json_float(mpc_config.cost.symmetry_shift),
    },
    "safety": {
      "sensor_gate": float(sensor_gate) if math.isfinite(sensor_gate) else "inf",
      "command_margin": float(command_margin),
    },
    "metadata": dict(metadata or {}),
  }
  header["relock"] = dict(runtime.RELOCK_DEFAULTS, enabled=bool(relock))
  return FrozenController(header, arrays)


def _version(dist: str) -> str:
  try:
    return importlib.metadata.version(dist)
  except importlib.metadata.PackageNotFoundError:
    return "unknown"
