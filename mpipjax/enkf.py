"""Ensemble Bayesian interaction primitives (EnBIP): the filter over phase and weights.

State of member `j`: `x_j = [phi_j, phidot_j, w_j]`; the ensemble `X` is `(E, 2 + W)`.

Predict (constant phase velocity, piecewise white-noise acceleration on `(phi, phidot)`):

    phi += phidot dt,   Q = q [[dt^4/4, dt^3/2], [dt^3/2, dt^2]]

with `dt` the number of samples (at the demonstrations' rate) since the last update, so irregular
updates work. For cyclic models a member whose phase passes 1 wraps to `phi - 1`, and its weights
are pulled toward its prior member: `w <- w + pull (w_prior - w)` (default `pull = 0.25`: the last
stride stays most of the estimate, while the spread that the updates shrink is partly restored so
the filter keeps adapting stride after stride).

Update with observation `y` and mask `m` (NaN in `y` also counts as unobserved), `h(x_j)_d =
Phi(phi_j)^T w_{j,d}`, `A = X - mean`, `HA = HX - mean`:

    S = HA^T HA / (E - 1) + R,   K = A^T HA S^{-1} / (E - 1),
    X_j <- X_j + K (y + sqrt(R) eps_j - h(x_j))                      ("stochastic", Eq. 4-9)

Unobserved channels get identity rows/columns in `S` and zero gain columns; shapes never change.
The deterministic square-root update ("sqrt") is a serial ensemble square-root filter (Whitaker &
Hamill 2002) over the observed channels, with the predicted observations carried as augmented
state, computed in closed form from one Cholesky factor of the innovation covariance
(``_sqrt_transform``): no random numbers, and for a linear observation it gives the exact Kalman posterior mean
and covariance of the ensemble prior at any ensemble size. The device runtime uses it.

For cyclic models the phase mean and anomalies are circular.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax.config import FilterSection
from mpipjax.primitives import IPModel

UPDATES = ("stochastic", "sqrt")
INITS = ("demos", "prior")


@dataclasses.dataclass(frozen=True)
class FilterConfig:
  """Static (shape-fixing) filter settings.

  Attributes:
    ensemble_size: members `E`; `None` means one per demonstration (the paper's default). With
      `init="demos"` it must be `None` or the number of demonstrations.
    init: "demos" (members are the demonstration weights) or "prior" (`E` draws of N(mu, Sigma)).
    update: "stochastic" (perturbed observations) or "sqrt" (deterministic square root).
  """

  ensemble_size: int | None = FilterSection.ensemble_size
  init: Literal["demos", "prior"] = FilterSection.init
  update: Literal["stochastic", "sqrt"] = FilterSection.update

  def __post_init__(self):
    if self.init not in INITS:
      raise ValueError(f"init: expected one of {INITS}, got {self.init!r}")
    if self.update not in UPDATES:
      raise ValueError(f"update: expected one of {UPDATES}, got {self.update!r}")
    if self.ensemble_size is not None and (
      not isinstance(self.ensemble_size, (int, np.integer)) or self.ensemble_size < 2
    ):
      raise ValueError(
        f"ensemble_size: expected an integer >= 2 or None, got {self.ensemble_size!r}"
      )


class FilterParams(NamedTuple):
  """Traced filter settings: changing them never recompiles (sweeps vmap over them).

  Attributes:
    observation_noise: `(D,)` noise variance `R_d` per channel (default: the fit's).
    noise_scale: scalar factor on `observation_noise`.
    phase_process_noise: `q` of the white-noise acceleration model, (phase/sample^2)^2 per sample.
    initial_phase_mean: mean of the members' initial phase.
    initial_phase_std: std of the members' initial phase.
    phase_velocity_std_scale: factor on the prior std of the initial phase velocity.
    wrap_pull: in [0, 1], pull of a wrapping member's weights toward its prior member.
  """

  observation_noise: jax.Array
  noise_scale: jax.Array
  phase_process_noise: jax.Array
  initial_phase_mean: jax.Array
  initial_phase_std: jax.Array
  phase_velocity_std_scale: jax.Array
  wrap_pull: jax.Array


class FilterState(NamedTuple):
  """The ensemble `(E, 2 + W)` (`[phase, phase velocity, weights]`) and the prior weights."""

  ensemble: jax.Array
  prior_weights: jax.Array

  @property
  def phase(self) -> jax.Array:
    return self.ensemble[:, 0]

  @property
  def phase_velocity(self) -> jax.Array:
    return self.ensemble[:, 1]

  @property
  def weights(self) -> jax.Array:
    return self.ensemble[:, 2:]


class Diagnostics(NamedTuple):
  """Per-step outputs: circular phase mean and std, predicted observation mean, the mask
  actually used (after NaNs were treated as missing), and whether the step ran (False for the
  padding past a sequence's ``length`` in :func:`filter`: there the state is held and the other
  fields describe the held state)."""

  phase_mean: jax.Array
  phase_std: jax.Array
  predicted_observation: jax.Array
  used_mask: jax.Array
  active: jax.Array


def default_params(model: IPModel, **overrides) -> FilterParams:
  """Filter params with the fit's observation noise; keyword overrides by field name.

  The defaults are ``config.FilterSection``'s (what a config file without ``[filter]`` runs).
  """
  dtype = model.weight_mean.dtype
  base = dict(observation_noise=model.observation_noise, **FilterSection().param_values())
  unknown = set(overrides) - set(base)
  if unknown:
    raise ValueError(f"unknown filter param(s) {sorted(unknown)}; valid: {sorted(base)}")
  base.update(overrides)
  return FilterParams(**{k: jnp.asarray(v, dtype) for k, v in base.items()})


def ensemble_size(model: IPModel, config: FilterConfig) -> int:
  n = model.demo_weights.shape[0]
  if config.init == "demos":
    if config.ensemble_size not in (None, n):
      raise ValueError(
        f"ensemble_size: init='demos' uses one member per demonstration ({n}), "
        f"got {config.ensemble_size}; use init='prior' for other sizes"
      )
    return n
  return config.ensemble_size or n


def init(model: IPModel, config: FilterConfig, params: FilterParams, key: jax.Array) -> FilterState:
  """The initial ensemble: demo weights or prior draws, phase and phase velocity from priors."""
  e = ensemble_size(model, config)
  k_w, k_p, k_v = jax.random.split(key, 3)
  dtype = model.weight_mean.dtype
  if config.init == "demos":
    weights = model.demo_weights
  else:
    chol = jnp.linalg.cholesky(model.weight_cov)
    weights = (
      model.weight_mean + jax.random.normal(k_w, (e, model.weight_mean.shape[0]), dtype) @ chol.T
    )
  phase = params.initial_phase_mean + params.initial_phase_std * jax.random.normal(k_p, (e,), dtype)
  phase = _wrap_phase(model, phase)
  vel_std = params.phase_velocity_std_scale * jnp.sqrt(model.phase_velocity_var)
  velocity = model.phase_velocity_mean + vel_std * jax.random.normal(k_v, (e,), dtype)
  ensemble = jnp.concatenate([phase[:, None], velocity[:, None], weights], axis=1)
  return FilterState(ensemble, weights)


def predict(
  model: IPModel,
  params: FilterParams,
  state: FilterState,
  key: jax.Array | None,
  dt_steps=1.0,
  noise=None,
) -> FilterState:
  """Propagate every member `dt_steps` samples (constant phase velocity + process noise).

  ``noise``: `(E,)` the standard normal draws of the process noise (default: drawn from
  ``key``, as :func:`step_noise` draws them)."""
  x = state.ensemble
  dt = jnp.asarray(dt_steps, x.dtype)
  if noise is None:
    if key is None:
      raise ValueError("key: predict draws its process noise from a PRNG key or takes noise")
    eps = jax.random.normal(key, (x.shape[0],), x.dtype)
  elif jnp.shape(noise) != (x.shape[0],):
    raise ValueError(
      f"noise: expected shape ({x.shape[0]},) (one draw per member), got {jnp.shape(noise)}"
    )
  else:
    eps = noise
  # Q = q g g^T with g = [dt^2/2, dt] is rank one: sample it through g.
  noise = jnp.sqrt(params.phase_process_noise) * eps
  phase = x[:, 0] + x[:, 1] * dt + noise * dt**2 / 2
  velocity = x[:, 1] + noise * dt
  weights = x[:, 2:]
  if model.layout.cyclic:
    wrapped = phase >= 1.0
    weights = jnp.where(
      wrapped[:, None], weights + params.wrap_pull * (state.prior_weights - weights), weights
    )
  phase = _wrap_phase(model, phase)
  return state._replace(
    ensemble=jnp.concatenate([phase[:, None], velocity[:, None], weights], axis=1)
  )


def observe(model: IPModel, ensemble: jax.Array) -> jax.Array:
  """`h(x_j)`: every member's channels at its own phase, `(E, D)`."""
  feats = model.basis(ensemble[:, 0])  # (E, B)
  return jnp.einsum("eb,edb->ed", feats, model.channel_weights(ensemble[:, 2:]))


def _wrap_phase(model: IPModel, phase):
  if model.layout.cyclic:
    return jnp.mod(phase, 1.0)
  return jnp.clip(phase, 0.0, 1.0)


def _mean_and_anomalies(model: IPModel, x: jax.Array):
  """Ensemble mean and anomalies; circular in the phase column for cyclic models."""
  mean = x.mean(axis=0)
  anomalies = x - mean
  if model.layout.cyclic:
    ang = 2 * jnp.pi * x[:, 0]
    phase_mean = jnp.mod(jnp.arctan2(jnp.sin(ang).mean(), jnp.cos(ang).mean()) / (2 * jnp.pi), 1.0)
    d = jnp.mod(x[:, 0] - phase_mean + 0.5, 1.0) - 0.5
    mean = mean.at[0].set(phase_mean)
    anomalies = anomalies.at[:, 0].set(d)
  return mean, anomalies


def _clean(model: IPModel, obs, mask):
  d = model.layout.n_channels
  obs = jnp.asarray(obs)
  if obs.shape != (d,):
    raise ValueError(
      f"obs: expected shape ({d},) (one value per channel "
      f"{list(model.layout.names)}), got {obs.shape}"
    )
  mask = jnp.ones((d,), bool) if mask is None else jnp.asarray(mask)
  if mask.shape != (d,):
    raise ValueError(f"mask: expected shape ({d},), got {mask.shape}")
  used = jnp.logical_and(mask.astype(bool), jnp.isfinite(obs))
  # NaN never reaches arithmetic (keeps values and gradients finite).
  return jnp.where(used, obs, 0.0).astype(model.weight_mean.dtype), used


def update(
  model: IPModel,
  params: FilterParams,
  state: FilterState,
  obs,
  mask=None,
  key: jax.Array | None = None,
  method: str = FilterSection.update,
  noise=None,
) -> FilterState:
  """Condition the ensemble on one observation (channels with `mask` False or NaN are skipped).

  Args:
    model: the fitted IP.
    params: filter params (observation noise and scale).
    state: the predicted ensemble.
    obs: `(D,)` observation, any value (NaN included) where unobserved.
    mask: `(D,)` bool, True where observed; `None` observes every finite channel.
    key: PRNG key for the perturbed observations (stochastic method only).
    method: "stochastic" or "sqrt" (deterministic).
    noise: `(E, D)` standard normal draws of the perturbations instead of ``key``'s
      (stochastic method only; :func:`step_noise`).
  """
  if method not in UPDATES:
    raise ValueError(f"method: expected one of {UPDATES}, got {method!r}")
  y, used = _clean(model, obs, mask)
  m = used.astype(y.dtype)
  r = params.noise_scale * params.observation_noise
  x = state.ensemble
  e = x.shape[0]
  hx = observe(model, x)
  mean, a = _mean_and_anomalies(model, x)
  hbar = hx.mean(axis=0)
  ha = hx - hbar

  if method == "stochastic":
    if key is None and noise is None:
      raise ValueError("key: the stochastic update needs a PRNG key")
    s = ha.T @ ha / (e - 1) + jnp.diag(r)
    mm = m[:, None] * m[None, :]
    s = s * mm + jnp.diag(1.0 - m)
    cross = (a.T @ ha / (e - 1)) * m  # (S, D), zero columns where unobserved
    chol = jnp.linalg.cholesky(s)
    gain_t = jax.scipy.linalg.cho_solve((chol, True), cross.T)  # (D, S) = K^T
    if noise is not None and jnp.shape(noise) != hx.shape:
      raise ValueError(
        f"noise: expected shape {hx.shape} (members x channels), got {jnp.shape(noise)}"
      )
    if noise is not None:
      eps = noise
    else:
      assert key is not None  # checked above
      eps = jax.random.normal(key, hx.shape, y.dtype)
    innovation = (y + jnp.sqrt(r) * eps - hx) * m
    x_new = x + innovation @ gain_t
  else:
    shrink, shift = _sqrt_transform(ha * m, a, (y - hbar) * m, r, e)
    x_new = (mean + shift) + (a - shrink)

  phase = _wrap_phase(model, x_new[:, 0])
  return state._replace(ensemble=x_new.at[:, 0].set(phase))


def _sqrt_transform(y_anom, a, innovation, r, e: int):
  """The serial square-root update (Whitaker & Hamill) over all channels, in closed form.

  Serial step `j` maps the augmented anomalies `z` to `(I - alpha_j h_j h_j^T / ((E-1) s_j)) z`
  (`h_j` the current anomalies of channel `j`, `s_j` their variance plus `r_j`, `alpha_j =
  1 / (1 + sqrt(r_j / s_j))`); composed over the channels, with `Y` the initial anomalies of the
  predictions (zero columns where unobserved), `P = Y^T A` and the innovation covariance
  `C = Y^T Y + (E - 1) R = L L^T` (Cholesky, `l = diag L`):

      s_j = l_j^2 / (E - 1),   U = I + diag(alpha) (diag(1/l) L^T - I)   (unit upper triangular),
      A <- A - Y U^{-1} diag(alpha / l) L^{-1} P,   mean <- mean + innovation^T C^{-1} P,

  which is the serial arithmetic up to rounding, in one factorisation instead of a scan of `D`
  rank-one updates of the whole ensemble (an unobserved channel: zero column of `Y`, zero
  innovation, so it moves nothing). Returns `(shrink, shift)`: `A - shrink`, `mean + shift`."""
  em1 = e - 1
  eye = jnp.eye(y_anom.shape[1], dtype=a.dtype)
  c = y_anom.T @ y_anom + em1 * jnp.diag(r)
  chol = jnp.linalg.cholesky(c)
  l_diag = jnp.diag(chol)
  alpha = 1.0 / (1.0 + jnp.sqrt(em1 * r) / l_diag)
  u = eye + alpha[:, None] * (chol.T / l_diag[:, None] - eye)
  chol_inv = jax.scipy.linalg.solve_triangular(chol, eye, lower=True)
  gain = jax.scipy.linalg.solve_triangular(u, (alpha / l_diag)[:, None] * chol_inv, lower=False)
  p = y_anom.T @ a
  shrink = (y_anom @ gain) @ p
  shift = ((chol_inv @ innovation) @ chol_inv) @ p
  return shrink, shift


def step(
  model: IPModel,
  params: FilterParams,
  state: FilterState,
  obs,
  mask,
  key: jax.Array,
  *,
  method: str = FilterSection.update,
  dt_steps=1.0,
):
  """Predict `dt_steps` samples ahead, then update on `obs`. Returns `(state, Diagnostics)`."""
  k_pred, k_upd = jax.random.split(key)
  return _step_with(model, params, state, obs, mask, k_pred, k_upd, None, None, method, dt_steps)


def _step_with(model, params, state, obs, mask, k_pred, k_upd, eps_pred, eps_upd, method, dt_steps):
  """``step`` with its keys, or its draws (``step_noise``) where given."""
  state = predict(model, params, state, k_pred, dt_steps, noise=eps_pred)
  y_pred = observe(model, state.ensemble).mean(axis=0)
  _, used = _clean(model, obs, mask)
  state = update(model, params, state, obs, mask, k_upd, method, noise=eps_upd)
  phase_mean, phase_std = phase_stats(model, state)
  return state, Diagnostics(phase_mean, phase_std, y_pred, used, jnp.ones((), bool))


def step_noise(model: IPModel, key: jax.Array, ensemble_size: int, method: str, dtype):
  """The standard normal draws :func:`step` makes from ``key``: `(E,)` process noise and, for
  the stochastic update, `(E, D)` observation perturbations (None for "sqrt")."""
  k_pred, k_upd = jax.random.split(key)
  eps_pred = jax.random.normal(k_pred, (ensemble_size,), dtype)
  if method != "stochastic":
    return eps_pred, None
  # the update draws in the model's dtype (its cleaned observation's), as ``update`` does
  shape = (ensemble_size, model.layout.n_channels)
  return eps_pred, jax.random.normal(k_upd, shape, model.weight_mean.dtype)


class OnlineFilter(NamedTuple):
  """A filter for one stream, one observation at a time (``online``).

  Attributes:
    step: `(ensemble, key, obs, mask) -> (ensemble, key, phase_mean)`, jitted: predict and update
      on one observation (`mask` `(D,)` bool, or NaN in `obs`, marks the unobserved channels).
    ensemble: `(E, 2 + W)` the initial ensemble.
    key: the key of the first step.
    prior_weights: `(E, W)` the members' prior weights the wrap pulls toward (fixed).
  """

  step: Callable
  ensemble: jax.Array
  key: jax.Array
  prior_weights: jax.Array


def online(
  model: IPModel,
  config: FilterConfig,
  params: FilterParams,
  key: jax.Array,
  *,
  dt_steps=1.0,
  donate: bool = True,
) -> OnlineFilter:
  """The fused online filter: ``step`` as one jitted call per observation, its constants baked in.

  Everything that does not depend on the observation's values is done here, once: the shape and
  structure checks of ``step`` / ``update`` (they ran at trace time anyway), the model and the
  params (constants of the compiled program, not arguments), the prior weights (fixed for a
  stream), the observation noise `R = noise_scale R_0`. Per call only the ensemble, the key, the
  observation and its mask cross into the program, and only the ensemble, the next key and the
  phase mean come back (every extra array costs per-call time from Python); the ensemble's
  buffer is donated (updated in place where the backend allows). The arithmetic is ``step``'s:
  the same ensemble to rounding (``tests/test_enkf_online.py``).

  Args:
    model, config, params: as for ``init`` / ``step`` (``config.update`` is the update).
    key: PRNG key: split into the initial ensemble's and the first step's.
    dt_steps: samples between observations (a Python float: a constant of the program).
    donate: donate the ensemble's buffer to the step (the caller must not reuse the input).

  Returns:
    ``OnlineFilter``; a stream is ``e, k = f.ensemble, f.key`` then, per observation,
    ``e, k, phase = f.step(e, k, y, m)``.

  Raises:
    ValueError: bad settings (as ``init``), a `dt_steps` that is not a finite number >= 0.
  """
  dt = float(dt_steps)
  if not (np.isfinite(dt) and dt >= 0):
    raise ValueError(f"dt_steps: expected a finite number >= 0, got {dt_steps!r}")
  k_init, key = jax.random.split(key)
  state0 = init(model, config, params, k_init)
  prior = state0.prior_weights
  method = config.update

  def step_fn(ensemble, key, obs, mask):
    key, k_step = jax.random.split(key)
    state, diag = step(
      model, params, FilterState(ensemble, prior), obs, mask, k_step, method=method, dt_steps=dt
    )
    return state.ensemble, key, diag.phase_mean

  compiled = jax.jit(step_fn, donate_argnums=(0,) if donate else ())

  return OnlineFilter(compiled, state0.ensemble, key, prior)


class OnlineStream:
  """One stream filtered one observation at a time, its random draws made ahead in blocks.

  The same filter as :func:`online` (the same keys, draws and arithmetic: the same ensemble to
  rounding), but the per-call program takes the step's standard normal draws as an argument:
  they are drawn ``block`` steps at a time by one program (:func:`step_noise` in a scan over the
  stream's key chain). On a CPU the step's own three PRNG calls (two key splits and the draw)
  cost about half of a call from Python (threefry runs as rolled loops there); a block of 64
  costs ~6 us a step. State is kept here: ``phase = s.step(obs, mask)``; ``s.ensemble`` is the
  current ensemble (its buffer is donated to the next step: copy it to keep it), ``s.key`` the
  key the next block is drawn from.

  Made by :func:`online_stream`.
  """

  def __init__(self, model, config, params, key, dt_steps: float = 1.0, block: int = 64):
    if not (isinstance(block, (int, np.integer)) and not isinstance(block, bool) and block >= 1):
      raise ValueError(f"block: expected an int >= 1 (steps drawn ahead), got {block!r}")
    block = int(block)
    f = online(model, config, params, key, dt_steps=dt_steps)
    self.prior_weights = f.prior_weights
    self.ensemble = f.ensemble
    self.key = f.key
    self.block = block
    method, dt, prior = config.update, float(dt_steps), f.prior_weights
    e, dtype = f.ensemble.shape[0], f.ensemble.dtype

    def draws(key):
      def body(key, _):
        key, k_step = jax.random.split(key)  # as online's step
        return key, step_noise(model, k_step, e, method, dtype)

      return jax.lax.scan(body, key, None, length=block)

    def step_fn(ensemble, eps_pred, eps_upd, obs, mask):
      state, diag = _step_with(
        model,
        params,
        FilterState(ensemble, prior),
        obs,
        mask,
        None,
        None,
        eps_pred,
        eps_upd,
        method,
        dt,
      )
      return state.ensemble, diag.phase_mean

    self._draws = jax.jit(draws)
    self._step = jax.jit(step_fn, donate_argnums=(0,))
    self._pred: np.ndarray | None = None
    self._upd: np.ndarray | None = None
    self._next = block  # the row of the block the next step uses

  def step(self, obs, mask):
    """Predict and update on one observation (`obs` `(D,)`, `mask` `(D,)` bool, or NaN in
    `obs`, marks the unobserved channels); returns the phase mean (a device scalar)."""
    if self._next == self.block:
      self.key, (pred, upd) = self._draws(self.key)
      self._pred = np.asarray(pred)
      self._upd = None if upd is None else np.asarray(upd)
      self._next = 0
    i = self._next
    upd = None if self._upd is None else self._upd[i]
    self.ensemble, phase = self._step(self.ensemble, self._pred[i], upd, obs, mask)
    self._next += 1
    return phase


def online_stream(
  model: IPModel,
  config: FilterConfig,
  params: FilterParams,
  key: jax.Array,
  *,
  dt_steps=1.0,
  block: int = 64,
) -> OnlineStream:
  """An :class:`OnlineStream`: :func:`online`'s filter (same arguments) with its random draws
  made ``block`` steps ahead.

  Raises:
    ValueError: as :func:`online`; a ``block`` that is not an int >= 1.
  """
  return OnlineStream(model, config, params, key, dt_steps, block)


def filter(
  model: IPModel,
  params: FilterParams,
  state: FilterState,
  observations,
  masks=None,
  key: jax.Array | None = None,
  *,
  method: str = FilterSection.update,
  dt_steps=1.0,
  length=None,
):
  """Run `step` over a `(T, D)` sequence with `lax.scan`. Returns `(final_state, Diagnostics)`
  with `(T, ...)` leaves. `masks` is `(T, D)` bool or `None` (every finite value observed).

  `length` (an int, may be traced): only the first `length` steps run; the state is held from
  there on, so the final state is the state after `length` steps, and ``Diagnostics.active``
  marks the steps that ran. With it, sequences of different lengths padded to one `T` filter in
  one vmapped program (:func:`filter_sequences`).
  """
  observations = jnp.asarray(observations)
  d = model.layout.n_channels
  if observations.ndim != 2 or observations.shape[1] != d:
    raise ValueError(f"observations: expected shape (T, {d}), got {observations.shape}")
  if masks is None:
    masks = jnp.ones(observations.shape, bool)
  masks = jnp.asarray(masks)
  if masks.shape != observations.shape:
    raise ValueError(f"masks: expected shape {observations.shape}, got {masks.shape}")
  key = jax.random.PRNGKey(0) if key is None else key
  keys = jax.random.split(key, observations.shape[0])

  def body(s, inp):
    y, m, k = inp
    return step(model, params, s, y, m, k, method=method, dt_steps=dt_steps)

  if length is None:
    return jax.lax.scan(body, state, (observations, masks, keys))
  _check_length(length, observations.shape[0])
  steps = jnp.arange(observations.shape[0])

  def held(s, inp):
    t, y, m, k = inp
    new, diag = body(s, (y, m, k))
    run = t < length
    s = jax.tree.map(lambda a, b: jnp.where(run, a, b), new, s)
    phase_mean, phase_std = phase_stats(model, s)
    y_held = observe(model, s.ensemble).mean(axis=0)
    return s, Diagnostics(
      jnp.where(run, diag.phase_mean, phase_mean),
      jnp.where(run, diag.phase_std, phase_std),
      jnp.where(run, diag.predicted_observation, y_held),
      diag.used_mask & run,
      run,
    )

  return jax.lax.scan(held, state, (steps, observations, masks, keys))


def _check_length(length, t_steps: int) -> None:
  if isinstance(length, jax.core.Tracer):
    return
  a = np.asarray(length)
  if a.ndim != 0 or not np.issubdtype(a.dtype, np.integer) or not 0 <= int(a) <= t_steps:
    raise ValueError(f"length: expected an integer in [0, {t_steps}], got {length!r}")


def filter_sequences(
  model: IPModel,
  params: FilterParams,
  states: FilterState,
  observations,
  masks,
  lengths,
  keys: jax.Array,
  *,
  method: str = FilterSection.update,
  dt_steps=1.0,
):
  """:func:`filter` over a batch of `N` sequences of different lengths in one vmapped program.

  Args:
    states: initial states with a leading `(N,)` axis (e.g. ``jax.vmap(init)`` over keys, or
      :func:`from_ensemble` stacked).
    observations: `(N, T, D)`, each sequence padded to the longest `T` (any value past its
      length).
    masks: `(N, T, D)` bool, or None.
    lengths: `(N,)` integers in `[0, T]`.
    keys: `(N,)` PRNG keys.

  Returns:
    `(final_states, Diagnostics)` with leading `(N,)` and `(N, T)` axes; the final state of
    sequence `n` is its state after `lengths[n]` steps (with the stochastic update or phase
    process noise, its random draws are those of its key split over the padded `T` steps).
  """
  observations = jnp.asarray(observations)
  if observations.ndim != 3:
    raise ValueError(f"observations: expected shape (N, T, D), got {observations.shape}")
  n, t_steps = observations.shape[:2]
  masks = jnp.ones(observations.shape, bool) if masks is None else jnp.asarray(masks)
  if masks.shape != observations.shape:
    raise ValueError(f"masks: expected shape {observations.shape}, got {masks.shape}")
  if isinstance(lengths, jax.core.Tracer):  # checked where the values are known
    if lengths.shape != (n,) or not jnp.issubdtype(lengths.dtype, jnp.integer):
      raise ValueError(f"lengths: expected ({n},) integers, got {lengths.shape} {lengths.dtype}")
  else:
    a = np.asarray(lengths)
    if (
      a.shape != (n,)
      or not np.issubdtype(a.dtype, np.integer)
      or (a < 0).any()
      or (a > t_steps).any()
    ):
      raise ValueError(f"lengths: expected ({n},) integers in [0, {t_steps}], got {a.tolist()!r}")
  if jax.tree.leaves(states)[0].shape[0] != n or jnp.shape(keys)[0] != n:
    raise ValueError(f"states, keys: expected a leading axis of {n} (one per sequence)")

  def one(s, o, m, length, k):
    return filter(model, params, s, o, m, k, method=method, dt_steps=dt_steps, length=length)

  return jax.vmap(one)(states, observations, masks, jnp.asarray(lengths), keys)


def from_ensemble(
  model: IPModel, phase, phase_velocity, weights, prior_weights=None
) -> FilterState:
  """A filter state from given members (e.g. another run's, or members drawn elsewhere).

  Args:
    phase, phase_velocity: `(E,)` per member (the phase is wrapped for cyclic models).
    weights: `(E, W)` basis weights, ``W = model.weight_mean.shape[0]``.
    prior_weights: `(E, W)` the members' prior weights (what ``wrap_pull`` pulls toward at
      the wrap); default `weights`.

  Raises:
    ValueError: a shape that does not fit the model or the ensemble, fewer than 2 members, or
      non-finite values.
  """
  dtype = model.weight_mean.dtype
  w_dim = model.weight_mean.shape[0]
  weights = jnp.asarray(weights, dtype)
  if weights.ndim != 2 or weights.shape[1] != w_dim or weights.shape[0] < 2:
    raise ValueError(f"weights: expected shape (E >= 2, {w_dim}), got {weights.shape}")
  e = weights.shape[0]
  prior = weights if prior_weights is None else jnp.asarray(prior_weights, dtype)
  if prior.shape != weights.shape:
    raise ValueError(f"prior_weights: expected shape {weights.shape}, got {prior.shape}")
  cols = []
  for name, v in (("phase", phase), ("phase_velocity", phase_velocity)):
    v = jnp.asarray(v, dtype)
    if v.shape != (e,):
      raise ValueError(f"{name}: expected shape ({e},) (one per member), got {v.shape}")
    cols.append(v)
  for name, v in (
    ("phase", cols[0]),
    ("phase_velocity", cols[1]),
    ("weights", weights),
    ("prior_weights", prior),
  ):
    if not isinstance(v, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(v))):
      raise ValueError(f"{name}: expected finite values")
  ensemble = jnp.concatenate(
    [_wrap_phase(model, cols[0])[:, None], cols[1][:, None], weights], axis=1
  )
  return FilterState(ensemble, prior)


def phase_stats(model: IPModel, state: FilterState):
  """Ensemble phase mean and std (circular for cyclic models)."""
  mean, a = _mean_and_anomalies(model, state.ensemble)
  return mean[0], jnp.sqrt(jnp.mean(a[:, 0] ** 2))


def weight_posterior(state: FilterState):
  """Sample mean `(W,)` and covariance `(W, W)` of the members' weights."""
  w = state.weights
  mean = w.mean(axis=0)
  a = w - mean
  return mean, a.T @ a / (w.shape[0] - 1)


def forecast(model: IPModel, state: FilterState, phases, relative: bool = True):
  """Mean and variance over members of every channel at `phases` `(K,)`.

  With `relative=True` each member is evaluated at its own phase plus `phases` (how far ahead);
  otherwise at the absolute `phases`. Phases past 1 wrap for cyclic models (clip otherwise).

  Returns:
    `(mean, var)`, each `(K, D)`.
  """
  phases = jnp.atleast_1d(jnp.asarray(phases, state.ensemble.dtype))
  if phases.ndim != 1:
    raise ValueError(f"phases: expected shape (K,), got {phases.shape}")
  at = (
    state.phase[:, None] + phases[None, :]
    if relative
    else jnp.broadcast_to(phases, (state.ensemble.shape[0], phases.shape[0]))
  )
  at = _wrap_phase(model, at)
  values = jnp.einsum("ekb,edb->ekd", model.basis(at), model.channel_weights(state.weights))
  return values.mean(axis=0), values.var(axis=0, ddof=1)
