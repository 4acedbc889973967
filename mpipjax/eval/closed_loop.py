"""Closed-loop evaluation of prosthesis controllers on the simulated amputee walker.

Two engines (``ClosedLoopConfig.engine``):

* ``"mujoco"`` (default): plain MuJoCo stepped in threads (``continuation.BatchRunner``: the
  reflex walker is the JAX step vmapped over walkers once per walker control step, 10 ms), the
  one the walker was tuned on. Suits CPUs.
* ``"mjx"``: the whole loop (physics, walker, prosthesis controller, every channel) is one
  jitted MJX program per chunk (:mod:`mpipjax.sim.rollout`), batched over walkers and sharded
  over every visible device: thousands of walkers on a GPU. It runs in float64 (inside
  ``jax.enable_x64``): in float32 MJX the tuned walker falls within seconds (see
  ``walker.make_rollout_human``). Differences from the MuJoCo engine: the walker senses the
  current physics state instead of one physics step old, and samples are the state at the tick;
  falls are judged alike (pelvis below 0.6 m or pitched beyond 1 rad, or a diverged state).

The prosthesis controller (any :class:`mpipjax.controllers.Controller`) is vmapped over the
walkers and called every ``prosthesis_every`` walker control steps; between ticks the last command
holds. At a tick it sees the observed channels of :mod:`mpipjax.sim.sensors` computed from each
walker's current physics state (exactly the channels the demonstrations were made of), in the IP's
channel order with NaN where a channel is not observed (latent and control channels).

Every walker control step is recorded (100 Hz); after the run every channel of
:mod:`mpipjax.sim.sensors` is computed from the recorded states for the metrics. Walkers, their
perturbed initial states and seeds are the same for every controller evaluated with the same
config, so strides can be paired across controllers.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mpipjax import controllers as controllers_lib
from mpipjax import enkf
from mpipjax.biomech import metrics as metrics_lib
from mpipjax.biomech import strides as strides_lib
from mpipjax.config import Config, WorldConfig
from mpipjax.controllers import Controller, FilterControllerState
from mpipjax.primitives import IPModel
from mpipjax.sim import continuation as C
from mpipjax.sim import demos as demos_lib
from mpipjax.sim import sensors as sensors_lib
from mpipjax.sim import walker as walker_lib

FORECAST_AHEAD = (0.1, 0.2, 0.3)
ENGINES = ("mujoco", "mjx")


@dataclasses.dataclass(frozen=True)
class ClosedLoopConfig:
  """What one closed-loop evaluation runs.

  Attributes:
    walker: committed walker parameter set (``mpipjax/data/walker_<name>.json``).
    walkers: walkers in parallel, each from a perturbed start (joint sd, pelvis speed fraction).
    duration: simulated seconds per walker.
    prosthesis_every: prosthesis-controller tick every this many walker control steps (10 ms).
    joint_sd: sd of the initial joint-angle perturbation (rad).
    speed_frac: half-width of the initial pelvis-speed perturbation (fraction).
    seed: seed of the initial states (same seed = same walkers for every controller).
    skip_strides: strides dropped at the start (start-up transient).
    min_stride, max_stride: strides outside this duration (s) are not counted.
    max_strides: stride slots per walker (static size of the metric arrays).
    threads: MuJoCo threads (None: all cores; ``"mujoco"`` engine).
    engine: ``"mujoco"`` (plain MuJoCo threads) or ``"mjx"`` (one batched MJX program, GPU).
    chunk_seconds: simulated seconds per jitted chunk (``"mjx"``: host progress granularity).
    world: the prosthesis (``config.WorldConfig``: spring stiffness, damping, offset bounds).
  """

  walker: str = "amputee"
  walkers: int = 8
  duration: float = 20.0
  prosthesis_every: int = 2
  joint_sd: float = 0.02
  speed_frac: float = 0.05
  seed: int = 0
  skip_strides: int = 2
  min_stride: float = 0.6
  max_stride: float = 2.0
  max_strides: int = 64
  threads: int | None = None
  engine: str = "mujoco"
  chunk_seconds: float = 1.0
  world: WorldConfig = WorldConfig()

  def __post_init__(self):
    if self.engine not in ENGINES:
      raise ValueError(f"engine: expected one of {ENGINES}, got {self.engine!r}")
    if not self.chunk_seconds > 0:
      raise ValueError(f"chunk_seconds: expected > 0 s, got {self.chunk_seconds!r}")
    for name in ("walkers", "prosthesis_every", "max_strides"):
      v = getattr(self, name)
      if not (isinstance(v, (int, np.integer)) and v >= 1):
        raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
    if not self.duration > 0:
      raise ValueError(f"duration: expected > 0 s, got {self.duration!r}")
    if not 0 < self.min_stride < self.max_stride:
      raise ValueError(
        f"min_stride, max_stride: need 0 < min < max, got {self.min_stride}, {self.max_stride}"
      )


class ClosedLoopRun(NamedTuple):
  """One controller's closed-loop run.

  Attributes:
    name: controller label.
    channels: names of the recorded channels (:mod:`mpipjax.sim.sensors`).
    values: (n, T, C) every channel at every walker control step.
    dt: sample period of ``values`` (s).
    strides: batched :class:`metrics.StrideWindows` (n, S), prosthetic heel strike to the next.
    time_alive: (n,) seconds walked before falling (duration if it did not fall).
    fell: (n,) bool.
    commands: (n, T) the prosthesis offset commanded at every step (rad).
    forecasts: dict latent channel -> (n, T, len(FORECAST_AHEAD)) filter forecast mean made at
      each step for each look-ahead (phase), NaN where the controller has no filter.
    forecast_phase_velocity: (n, T) filter phase velocity (phase per step) at each step.
    body_mass: kg.
    wall_s: wall time of the run (s).
    chunk_s: ``"mjx"`` engine: wall seconds of each jitted chunk (the first includes the
      compilation); empty for ``"mujoco"``.
  """

  name: str
  channels: tuple[str, ...]
  values: np.ndarray
  dt: float
  strides: metrics_lib.StrideWindows
  time_alive: np.ndarray
  fell: np.ndarray
  commands: np.ndarray
  forecasts: dict
  forecast_phase_velocity: np.ndarray
  body_mass: float
  wall_s: float
  chunk_s: tuple = ()


class Walkers(NamedTuple):
  """The simulated population shared by every controller of an evaluation (`copies` > 1: that
  many copies of a population of ``len(states) // copies``, from ``tile_walkers``).

  ``mjx_start`` holds what the MJX engine builds once per population and every controller's run
  reuses (its model, initial physics and human state, then the first run's initial rollout
  state); it belongs to this population alone (``make_walkers`` and ``tile_walkers`` give each
  population its own, empty).
  """

  tm: C.TuningModel
  params: walker_lib.WalkerParams
  states: np.ndarray
  control_dt: float
  slay: sensors_lib.SensorLayout
  mjx_start: dict
  copies: int = 1


def config_for(cfg: Config) -> ClosedLoopConfig:
  """The closed-loop walks of ``[eval]`` on ``[walker]`` in ``[world]``."""
  e = cfg.eval
  return ClosedLoopConfig(
    walker=cfg.walker.params,
    walkers=e.walkers,
    duration=e.duration,
    prosthesis_every=e.prosthesis_every,
    seed=e.seed,
    threads=cfg.threads,
    engine=e.engine,
    chunk_seconds=e.chunk_seconds,
    world=cfg.world,
  )


def controller_keys(walkers: Walkers, seed: int) -> jax.Array:
  """The controllers' PRNG keys, one per walker; the copies of ``tile_walkers`` share them, so
  copies that walk different settings differ only in the setting (common random numbers)."""
  n = len(walkers.states) // walkers.copies
  return jnp.tile(jax.random.split(jax.random.PRNGKey(seed), n), (walkers.copies, 1))


def make_walkers(config: ClosedLoopConfig) -> Walkers:
  params, meta = walker_lib.load_params(config.walker)
  if meta.get("model") != "amputee":
    raise ValueError(
      f"walker: set {config.walker!r} was tuned on {meta.get('model')!r}; "
      "closed-loop evaluation needs an amputee walker"
    )
  control_dt = float(meta.get("control_dt", 0.01))
  tm = C.tuning_model(demos_lib.model_config_for(meta, config.world))
  n = config.walkers
  batched = walker_lib.WalkerParams(
    np.broadcast_to(np.asarray(params.reflex), (n, 2, walker_lib.N_REFLEX)),
    np.broadcast_to(np.asarray(params.init), (n, walker_lib.N_INIT)),
  )
  states = C.initial_states(
    tm,
    batched,
    np.random.default_rng(config.seed),
    n,
    joint_sd=config.joint_sd,
    speed_frac=config.speed_frac,
  )
  return Walkers(
    tm, batched, states, control_dt, sensors_lib.sensor_layout(tm.model, tm.model_config), {}
  )


class _ChannelReader:
  """Sensor channels of many physics states (plain MuJoCo, one jitted channel program)."""

  def __init__(self, walkers: Walkers):
    self.m = walkers.tm.model
    self.slay = walkers.slay
    self.d = mujoco.MjData(self.m)
    self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    slay = self.slay
    self._observed = jax.jit(jax.vmap(lambda x: sensors_lib.compute_observed(x, slay)))
    self._all = jax.jit(jax.vmap(lambda x: sensors_lib.compute(x, slay)))
    self.names = tuple(c[0] for c in sensors_lib.channels(slay))
    self.observed_names = tuple(c[0] for c in sensors_lib.OBSERVED)

  def _inputs(self, states, ctrls):
    out = []
    for s, u in zip(states, ctrls):
      mujoco.mj_setState(self.m, self.d, s, self.spec)
      self.d.ctrl[:] = u
      mujoco.mj_forward(self.m, self.d)
      out.append(sensors_lib.inputs_from_mujoco(self.m, self.d, self.slay))
    return jax.tree.map(lambda *x: jnp.asarray(np.stack(x), jnp.float32), *out)

  def observed(self, states, ctrls) -> np.ndarray:
    return np.asarray(self._observed(self._inputs(states, ctrls)), np.float64)

  def all(self, states, ctrls, chunk: int = 512) -> np.ndarray:
    parts = []
    for i in range(0, len(states), chunk):
      batch = self._inputs(states[i : i + chunk], ctrls[i : i + chunk])
      n = len(states[i : i + chunk])
      if n < chunk and len(states) > chunk:  # pad: one compiled shape
        batch = jax.tree.map(
          lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], chunk - n, 0)]), batch
        )
      parts.append(np.asarray(self._all(batch), np.float64)[:n])
    return np.concatenate(parts, 0)


class _ControllerPolicy:
  """Adapts a vmapped :class:`Controller` to ``BatchRunner``'s offset-policy protocol."""

  def __init__(
    self,
    controller: Controller,
    model: IPModel | None,
    reader: _ChannelReader,
    walkers: Walkers,
    every: int,
    seed: int,
    latent: Sequence[str],
    mpc_params=None,
  ):
    self.reader, self.walkers, self.every, self.seed = reader, walkers, every, seed
    self.model, self.mpc_params = model, mpc_params
    self.obs_index, self.obs_mask = _observation_map(model)
    self._init = jax.jit(jax.vmap(controller.init))
    self._step = jax.jit(jax.vmap(controller.step))
    self.latent = tuple(latent)
    fc = _forecast_fn(model, self.latent)
    self._forecast = None if fc is None else jax.jit(jax.vmap(fc))

  def reset(self, n: int) -> None:
    self.state = _with_params(self._init(controller_keys(self.walkers, self.seed)), self.mpc_params)
    self.phys = self.walkers.states.copy()
    self.ctrl = np.zeros((n, self.walkers.tm.model.nu))
    self.calls = 0
    self.command = np.zeros(n)
    self.commands: list[np.ndarray] = []
    self.forecasts: list[np.ndarray] = []
    self.velocity: list[np.ndarray] = []
    # the latest forecast and phase velocity, none until the first filter tick
    self.last_forecast: tuple[np.ndarray, np.ndarray] | None = None
    self.controller_s = 0.0

  def observe(self, t, sd, state, ctrl, alive) -> None:
    self.phys, self.ctrl = state, ctrl

  def __call__(self, t: float, strike) -> np.ndarray:
    if self.calls % self.every == 0:
      t0 = time.perf_counter()
      observed = self.reader.observed(self.phys, self.ctrl)  # (n, n_observed)
      obs = np.where(self.obs_mask, observed[:, np.maximum(self.obs_index, 0)], np.nan)
      mask = np.broadcast_to(self.obs_mask, obs.shape)
      self.state, cmd, _ = self._step(self.state, jnp.asarray(obs, jnp.float32), mask)
      self.command = np.asarray(cmd, np.float64)[:, 0]
      if self._forecast is not None and isinstance(self.state, FilterControllerState):
        f, v = self._forecast(self.state)
        self.last_forecast = np.asarray(f), np.asarray(v)
      self.controller_s += time.perf_counter() - t0
    self.calls += 1
    self.commands.append(self.command.copy())
    if self.last_forecast is not None:
      self.forecasts.append(self.last_forecast[0].copy())
      self.velocity.append(self.last_forecast[1].copy())
    return self.command


def stride_cut(config: ClosedLoopConfig) -> strides_lib.StrideCut:
  """How the evaluation cuts strides (``biomech.strides``, ``"hysteresis"`` detector).

  Heel strikes come from :func:`mpipjax.biomech.events.detect` on the prosthetic foot's normal
  force (on above 0.1 body weight, off below 0.05, stance and swing at least 0.1 s): under a
  controller the load may chatter near the threshold, which the hysteresis ignores, and a strike
  is not delayed by a hold. The first ``skip_strides`` strides, strides outside
  ``[min_stride, max_stride]`` s and strides ending within 0.5 s of a fall are not counted, and
  at most ``max_strides``. The committed Table 1 was cut with exactly these settings.
  """
  return strides_lib.StrideCut(
    detector="hysteresis",
    on=0.1,
    off=0.05,
    min_stance=0.1,
    min_swing=0.1,
    skip=config.skip_strides,
    min_stride=config.min_stride,
    max_stride=config.max_stride,
    fall_margin=0.5,
    margin_always=False,
    max_strides=config.max_strides,
  )


def _observation_map(model: IPModel | None) -> tuple[np.ndarray, np.ndarray]:
  """For each of the controller's channels, its position in :data:`sensors.OBSERVED` (-1 where
  it is not observed: latent and control channels), and the observation mask."""
  observed_names = tuple(c[0] for c in sensors_lib.OBSERVED)
  names = model.layout.names if model is not None else observed_names + ("prosthesis_offset",)
  groups = (
    model.layout.groups if model is not None else ("observed",) * len(observed_names) + ("control",)
  )
  index = np.array(
    [
      observed_names.index(n) if (g == "observed" and n in observed_names) else -1
      for n, g in zip(names, groups)
    ]
  )
  return index, index >= 0


def _forecast_fn(model: IPModel | None, latent: Sequence[str]):
  """``controller state -> (forecast (n_latent, n_ahead), phase velocity)`` or None."""
  if model is None or not latent:
    return None
  idx = np.array([model.layout.index(n) for n in latent])
  ahead = jnp.asarray(FORECAST_AHEAD, model.weight_mean.dtype)

  def fc(state):
    if not isinstance(state, FilterControllerState):
      return None
    mean, _ = enkf.forecast(model, state.filter, ahead)
    return mean[:, idx].T, jnp.mean(state.filter.phase_velocity)

  return fc


def _with_params(state, mpc_params):
  return state if mpc_params is None else controllers_lib.with_mpc_params(state, mpc_params)


def tile_walkers(walkers: Walkers, k: int) -> Walkers:
  """`k` copies of the population, one after another (walker ``i + j n`` starts as walker `i`
  and draws its controller's random numbers as walker `i` does): `k` settings walked in one run
  on the same starts and draws (``run(..., mpc_params=...)``)."""
  if not (isinstance(k, (int, np.integer)) and k >= 1):
    raise ValueError(f"k: expected a positive number of copies, got {k!r}")
  tile = lambda x: np.concatenate([np.asarray(x)] * k, 0)
  return walkers._replace(
    params=walker_lib.WalkerParams(*map(tile, walkers.params)),
    states=tile(walkers.states),
    mjx_start={},
    copies=walkers.copies * int(k),
  )


def run(
  name: str,
  controller: Controller,
  walkers: Walkers,
  config: ClosedLoopConfig,
  model: IPModel | None = None,
  latent: Sequence[str] = (),
  progress: bool = True,
  mpc_params=None,
) -> ClosedLoopRun:
  """Run `controller` on every walker for `config.duration` seconds and record everything.

  Args:
    name: label of the controller (table row).
    controller: a :class:`Controller` for one walker; it is vmapped over walkers.
    walkers: from :func:`make_walkers` (the same for every controller of a comparison).
    config: the evaluation settings (``config.engine`` picks the simulator).
    model: the IP the controller's observations are ordered for (None: passive / FSM
      controllers built on the sensors' observed + control channels).
    latent: latent channels whose filter forecasts are logged (forecast quality).
    mpc_params: per-walker MPC numbers of an ``mpip`` controller (``mpc.MPCParams`` whose leaves
      have a leading walker axis; see ``controllers.with_mpc_params``): the walkers walk
      different settings, e.g. cost weights, in one program. None: the controller's own.
  """
  if mpc_params is not None:  # checked before any walking, on the states' shapes
    keys = jax.random.split(jax.random.PRNGKey(0), len(walkers.states))
    shapes = jax.eval_shape(jax.vmap(controller.init), keys)
    if not isinstance(shapes, FilterControllerState) or shapes.mpc is None:
      raise ValueError(f"mpc_params: controller {name!r} is not an mpip controller")
    controllers_lib.with_mpc_params(shapes, mpc_params)
  t0 = time.perf_counter()
  record = _record_mjx if config.engine == "mjx" else _record_mujoco
  chunk_s: list[float] = []
  names, values, time_alive, fell, commands, forecasts, velocity = record(
    name, controller, walkers, config, model, latent, progress, chunk_s, mpc_params
  )
  n, t_len = values.shape[:2]
  # A fallen walker's samples from its fall on (a frozen, possibly non-finite state) hold the
  # last sample before the fall: no stride is counted there, and no NaN reaches any metric.
  for w in range(n):
    if fell[w]:
      k = int(np.clip(np.floor(time_alive[w] / walkers.control_dt) - 1, 1, t_len))
      good = np.isfinite(values[w, :k]).all(axis=1)
      last = int(np.nonzero(good)[0][-1]) if good.any() else 0
      values[w, last + 1 :] = values[w, last]
  values = np.where(np.isfinite(values), values, 0.0)
  names = list(names)
  side = "l" if walkers.tm.model_config.prosthesis_side == "l" else "r"
  foot = (
    values[:, :, names.index(f"heel_force_{side}")] + values[:, :, names.index(f"toe_force_{side}")]
  )
  weight = float(walkers.tm.sensors.total_weight)
  cut = stride_cut(config)
  windows = [
    strides_lib.stride_windows(
      *strides_lib.cut_strides(
        foot[w], walkers.control_dt, cut, time_alive[w], config.duration, body_weight=weight
      ),
      config.max_strides,
    )
    for w in range(n)
  ]
  strides = metrics_lib.StrideWindows(*(np.stack([w[i] for w in windows]) for i in range(3)))
  fc = {}
  if forecasts is not None:
    fc = {c: forecasts[:, :, i, :] for i, c in enumerate(latent)}
  else:
    velocity = np.full((n, t_len), np.nan)
  return ClosedLoopRun(
    name,
    tuple(names),
    values,
    walkers.control_dt,
    strides,
    np.asarray(time_alive),
    np.asarray(fell),
    commands,
    fc,
    velocity,
    float(walkers.tm.sensors.total_weight / C.GRAVITY),
    time.perf_counter() - t0,
    tuple(chunk_s),
  )


def _record_mujoco(
  name, controller, walkers, config, model, latent, progress, chunk_s, mpc_params=None
):
  """The plain-MuJoCo engine: (names, values (n, T, C), time_alive, fell, commands (n, T),
  forecasts (n, T, L, A) or None, phase velocity (n, T))."""
  reader = _ChannelReader(walkers)
  policy = _ControllerPolicy(
    controller, model, reader, walkers, config.prosthesis_every, config.seed + 7, latent, mpc_params
  )
  runner = C.BatchRunner(
    walkers.tm,
    C.RolloutConfig(duration=config.duration, control_dt=walkers.control_dt),
    nthread=config.threads,
  )
  show = C.progress_printer(name, config.duration) if progress else None

  def on_step(t, sd, state, ctrl, alive):
    policy.observe(t, sd, state, ctrl, alive)
    if show is not None:
      show(t, sd, state, ctrl, alive)

  res = runner.run(walkers.params, walkers.states, offsets=policy, log=True, on_step=on_step)
  states, ctrls = res.log["state"], res.log["ctrl"]  # (n, T, nstate), (n, T, nu)
  n, t_len = states.shape[:2]
  values = reader.all(states.reshape(n * t_len, -1), ctrls.reshape(n * t_len, -1))
  values = values.reshape(n, t_len, -1)
  commands = np.stack(policy.commands, 1)[:, :t_len]
  forecasts, velocity = None, None
  if policy.forecasts:
    forecasts = np.stack(policy.forecasts, 1)[:, :t_len]  # (n, T, n_latent, n_ahead)
    velocity = np.stack(policy.velocity, 1)[:, :t_len]
  return reader.names, values, res.time_alive, res.fell, commands, forecasts, velocity


def _mjx_start(walkers: Walkers):
  """The MJX model of `walkers`, their initial physics and their initial human state.

  Every controller of a comparison starts from the same physics and walker (human) state, so
  these are built once per population (kept in ``walkers.mjx_start``; call inside
  ``jax.enable_x64``): the walkers' ``mjx.forward`` and initial reflex state are one ~25 s
  program to trace and compile on CPU.

  Returns:
    ``(m, mx, human_params, qpos, qvel, act, human_state)``; ``walkers.mjx_start["state"]`` holds
    the first run's initial :class:`~mpipjax.sim.rollout.RolloutState` (for the next runs to
    reuse with their own prosthesis state), None until then.
  """
  from mujoco import mjx

  from mpipjax.sim import model as model_lib

  cache = walkers.mjx_start
  # a population made by ``_replace`` with other starts shares the dict: rebuild for it
  if cache.get("states") is walkers.states:
    return cache["value"]
  cfg = walkers.tm.model_config
  m = model_lib.build_model(cfg)  # the tuning model without the walker's MuJoCo sensors
  tm = walkers.tm.model
  if (m.nq, m.nv, m.na, m.nu) != (tm.nq, tm.nv, tm.na, tm.nu):
    raise ValueError("walkers: the simulation model and the tuning model differ in size")
  d = mujoco.MjData(tm)
  q, v, a = [], [], []
  for st in walkers.states:
    mujoco.mj_setState(tm, d, st, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    q.append(d.qpos.copy())
    v.append(d.qvel.copy())
    a.append(d.act.copy())
  qpos, qvel, act = np.array(q), np.array(v), np.array(a)
  mx = mjx.put_model(m, impl="jax")
  slay = sensors_lib.sensor_layout(m, cfg)
  init_fn, _ = walker_lib.make_rollout_human(m, cfg, control_dt=walkers.control_dt)
  params = walker_lib.WalkerParams(
    jnp.asarray(walkers.params.reflex, jnp.float32), jnp.asarray(walkers.params.init, jnp.float32)
  )
  d0 = mjx.make_data(mx, impl="jax")

  def human_init(p, q, v, a):
    d = mjx.forward(mx, d0.replace(qpos=q, qvel=v, act=a))
    return init_fn(p, d, sensors_lib.observed_mjx(mx, d, slay))

  h_state = jax.jit(jax.vmap(human_init))(
    params, jnp.asarray(qpos), jnp.asarray(qvel), jnp.asarray(act)
  )
  cache.update(states=walkers.states, state=None, value=(m, mx, params, qpos, qvel, act, h_state))
  return cache["value"]


def _record_mjx(
  name, controller, walkers, config, model, latent, progress, chunk_s, mpc_params=None
):
  """The MJX engine (float64): the same outputs as :func:`_record_mujoco`."""
  from mpipjax.sim import rollout as rollout_lib

  with jax.enable_x64(True):
    m, mx, params, qpos, qvel, act, h_state = _mjx_start(walkers)
    cfg = walkers.tm.model_config
    dt = float(m.opt.timestep)
    per_tick = int(round(walkers.control_dt / dt))
    if abs(per_tick * dt - walkers.control_dt) > 1e-9:
      raise ValueError(
        f"walkers: control_dt {walkers.control_dt} is not a multiple of the physics step {dt}"
      )
    chunk = max(per_tick, int(round(config.chunk_seconds / walkers.control_dt)) * per_tick)
    obs_index, obs_mask = _observation_map(model)
    take, mask = jnp.asarray(np.maximum(obs_index, 0)), jnp.asarray(obs_mask)
    fc = _forecast_fn(model, latent)
    n = len(walkers.states)
    keys = controller_keys(walkers, config.seed + 7)
    c_state = _with_params(jax.vmap(controller.init)(keys), mpc_params)
    dtype = model.weight_mean.dtype if model is not None else jnp.float32

    def prosthesis_step(c, inputs):
      obs = jnp.where(mask, inputs.observed[take], jnp.nan).astype(dtype)
      c, cmd, _ = controller.step(c, obs, mask)
      return c, cmd[0]

    record_fn = None
    if fc is not None and isinstance(c_state, FilterControllerState):

      def record_fn(c):
        f, v = fc(c)
        return jnp.concatenate([f.reshape(-1), v.reshape(1)])

    _, human_step = walker_lib.make_rollout_human(m, cfg, control_dt=walkers.control_dt)
    walker_rc = C.RolloutConfig()  # the MuJoCo engine's fall criteria
    rc = rollout_lib.RolloutConfig(
      chunk_steps=chunk,
      record_every=per_tick,
      human_every=per_tick,
      prosthesis_every=per_tick * config.prosthesis_every,
      fall_height=walker_rc.min_pelvis_height,
      max_pitch=walker_rc.max_pitch,
    )
    ro = rollout_lib.make_rollout(
      m, cfg, human_step, prosthesis_step, rc, mx=mx, prosthesis_record=record_fn
    )
    start = walkers.mjx_start["state"]
    if start is None:
      start = rollout_lib.init_state(ro, m, qpos, qvel, h_state, c_state, act=act, theta_ref=0.0)
      walkers.mjx_start["state"] = start
    state = start._replace(walkers=start.walkers._replace(prosthesis=c_state))
    t_len = int(round(config.duration / walkers.control_dt))
    state, rec = rollout_lib.run(
      ro, params, state, t_len * per_tick, progress=progress, chunk_seconds=chunk_s
    )
    if progress:
      print(
        f"[{name}] {n} walkers x {config.duration:.0f} s on {jax.default_backend()}", flush=True
      )
  values = np.swapaxes(np.asarray(rec.values, np.float64), 0, 1)[:, :t_len]  # (n, T, C)
  fall_time = np.asarray(state.walkers.fall_time, np.float64)
  fell = np.asarray(state.walkers.fallen) & (fall_time <= config.duration)
  time_alive = np.where(fell, fall_time, config.duration)
  names = list(rec.channel_names)
  commands = values[:, :, names.index("prosthesis_offset")].copy()
  forecasts = velocity = None
  if rec.extra is not None:
    extra = np.swapaxes(np.asarray(rec.extra, np.float64), 0, 1)[:, :t_len]
    n_l, n_a = len(latent), len(FORECAST_AHEAD)
    forecasts = extra[:, :, : n_l * n_a].reshape(n, t_len, n_l, n_a)
    velocity = extra[:, :, -1]
  return tuple(names), values, time_alive, fell, commands, forecasts, velocity


def forecast_nrmse(
  run: ClosedLoopRun, steps_per_tick: float = 1.0, names=None, values=None
) -> dict:
  """Normalised RMSE of the filter's latent forecasts during closed-loop walking.

  A forecast made at step `t` for `Δphi` ahead is compared with the channel's recorded value at
  step `t + Δphi / phidot_t`, `phidot_t` the filter's phase velocity (phase per demonstration
  sample; the recording has `steps_per_tick` demonstration samples per step). NRMSE = RMSE / sd of
  the channel over the recorded strides. Only steps of walkers still walking at the target step
  count.

  Returns:
    {channel: {look-ahead: nrmse}}.
  """
  out = {}
  names = list(run.channels if names is None else names)
  values = run.values if values is None else values
  for ch, f in run.forecasts.items():
    y = values[:, :, names.index(ch)]
    n, t_len = y.shape
    alive_until = np.minimum((run.time_alive / run.dt).astype(int), t_len) - 1
    sd = float(np.std(np.concatenate([y[w, : max(alive_until[w], 1)] for w in range(n)])))
    res = {}
    for k, ahead in enumerate(FORECAST_AHEAD):
      dsteps = ahead / np.maximum(run.forecast_phase_velocity * steps_per_tick, 1e-6)
      target = np.arange(t_len)[None, :] + np.round(dsteps).astype(int)
      ok = (
        (target <= alive_until[:, None])
        & np.isfinite(f[:, :, k])
        & (np.arange(t_len)[None, :] >= 100)
      )  # skip the first second (filter warm-up)
      tgt = np.clip(target, 0, t_len - 1)
      err = f[:, :, k] - np.take_along_axis(y, tgt, axis=1)
      res[ahead] = float(np.sqrt(np.mean(err[ok] ** 2)) / max(sd, 1e-9)) if ok.any() else None
    out[ch] = res
  return out
