"""Closed-loop evaluation of prosthesis controllers on the simulated amputee walker.

Two engines (``ClosedLoopConfig.engine``, :mod:`mpipjax.sim.engines`) run the same walker step
in the same world with the same fall criterion (pelvis below 0.6 m or pitched beyond 1 rad, or a
diverged state):

* ``"mujoco"`` (default): plain MuJoCo stepped in threads, the reflex walker vmapped once per
  walker control step (10 ms); the engine the walker was tuned on. Suits CPUs.
* ``"mjx"``: the whole loop (physics, walker, prosthesis controller, every channel) is one
  jitted MJX program per chunk, batched over walkers and sharded over every visible device:
  thousands of walkers on a GPU. It runs in float64: in float32 MJX the tuned walker falls.

The prosthesis controller (any :class:`mpipjax.controllers.Controller`) is vmapped over the
walkers and called every ``prosthesis_every`` walker control steps; between ticks the last command
holds. At a tick it sees the observed channels of :mod:`mpipjax.sim.sensors` computed from each
walker's current physics state (exactly the channels the demonstrations were made of), in the IP's
channel order with NaN where a channel is not observed (latent and control channels).

Every channel of :mod:`mpipjax.sim.sensors` is recorded at every walker control step (100 Hz)
for the metrics. Walkers, their
perturbed initial states and seeds are the same for every controller evaluated with the same
config, so strides can be paired across controllers.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import controllers as controllers_lib
from mpipjax import costs as costs_lib
from mpipjax import enkf
from mpipjax.biomech import metrics as metrics_lib
from mpipjax.biomech import strides as strides_lib
from mpipjax.config import Config, WorldConfig
from mpipjax.controllers import Controller, FilterControllerState
from mpipjax.primitives import ChannelLayout, IPModel
from mpipjax.sim import demos as demos_lib
from mpipjax.sim import engines
from mpipjax.sim import sensors as sensors_lib
from mpipjax.sim import walker as walker_lib
from mpipjax.sim import world as world_lib
from mpipjax.sim.prosthesis import ControlledProsthesis, HostProsthesis
from mpipjax.sim.step import RolloutConfig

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
    noise: the walkers' motor and sensory noise (``walker.WalkerNoise``; default none). Walker
      ``i`` meets the same noise under every controller (and in every copy of
      ``tile_walkers``); populations of other seeds meet other noise
      (``WalkerNoise.for_population``).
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
  noise: walker_lib.WalkerNoise = walker_lib.WalkerNoise()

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
    mpc_log: an ``mpip`` controller's per-tick predictions at every step (held between ticks;
      ``controllers.mpip_log_dict``: "tick", "cost", "reference_cost", "phase",
      "phase_velocity" (phase/s), "signal_horizon", "control_horizon" (n, T), "term_values",
      "reference_term_values" (n, T, L), "term_names"); None for other controllers. Read it
      with ``eval.calibration.tick_log``.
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
  mpc_log: dict | None = None


class Walkers(NamedTuple):
  """The simulated population shared by every controller of an evaluation (`copies` > 1: that
  many copies of a population of ``len(states) // copies``, from ``tile_walkers``).

  ``engines`` holds the engines built for this population (:func:`engine_for`), which every
  controller's run reuses; it belongs to this population alone (``make_walkers`` and
  ``tile_walkers`` give each population its own, empty).
  """

  tm: world_lib.World
  params: walker_lib.WalkerParams
  states: np.ndarray
  control_dt: float
  engines: dict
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
    noise=cfg.walker.noise(),
  )


def controller_keys(walkers: Walkers, seed: int) -> jax.Array:
  """The controllers' PRNG keys, one per walker; the copies of ``tile_walkers`` share them, so
  copies that walk different settings differ only in the setting (common random numbers)."""
  n = len(walkers.states) // walkers.copies
  return jnp.tile(jax.random.split(jax.random.PRNGKey(seed), n), (walkers.copies, 1))


def make_walkers(config: ClosedLoopConfig) -> Walkers:
  params, meta = walker_lib.load_params(config.walker)
  if meta.get("model") not in demos_lib.AMPUTEE_MODELS:
    raise ValueError(
      f"walker: set {config.walker!r} was tuned on {meta.get('model')!r}; "
      f"closed-loop evaluation needs an amputee walker ({' or '.join(demos_lib.AMPUTEE_MODELS)})"
    )
  control_dt = float(meta.get("control_dt", 0.01))
  tm = world_lib.make_world(demos_lib.model_config_for(meta, config.world))
  n = config.walkers
  batched = walker_lib.tile_params(params, n)
  states = world_lib.initial_states(
    tm,
    batched,
    np.random.default_rng(config.seed),
    n,
    joint_sd=config.joint_sd,
    speed_frac=config.speed_frac,
  )
  return Walkers(tm, batched, states, control_dt, {})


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


def sensor_layout(sample_rate: float) -> ChannelLayout:
  """The channels a controller built without an IP sees (``run(..., model=None)``): those of
  :data:`sensors.OBSERVED` (the observed sensors and the control ``prosthesis_offset``)."""
  names, groups, units = (tuple(c[i] for c in sensors_lib.OBSERVED) for i in range(3))
  return ChannelLayout(names, groups, units, 1, float(sample_rate), True)


def _observation_map(model: IPModel | None) -> tuple[np.ndarray, np.ndarray]:
  """For each of the controller's channels, its position in :data:`sensors.OBSERVED` (-1 where
  it is not observed: latent and control channels), and the observation mask."""
  observed_names = tuple(c[0] for c in sensors_lib.OBSERVED)
  layout = model.layout if model is not None else sensor_layout(1.0)
  index = np.array(
    [
      observed_names.index(n) if (g == "observed" and n in observed_names) else -1
      for n, g in zip(layout.names, layout.groups)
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


def _with_settings(state, mpc_params, curves):
  if mpc_params is not None:
    state = controllers_lib.with_mpc_params(state, mpc_params)
  return state if curves is None else controllers_lib.with_curves(state, curves)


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
    engines={},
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
  curves=None,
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
    curves: per-walker offset curves ``(n, G)`` of a ``fixed_curve`` controller
      (``controllers.with_curves``): the walkers walk different curves in one program.
  """
  if mpc_params is not None:  # checked before any walking, on the states' shapes
    keys = jax.random.split(jax.random.PRNGKey(0), len(walkers.states))
    shapes = jax.eval_shape(jax.vmap(controller.init), keys)
    if not isinstance(shapes, FilterControllerState) or shapes.mpc is None:
      raise ValueError(f"mpc_params: controller {name!r} is not an mpip controller")
    controllers_lib.with_mpc_params(shapes, mpc_params)
  if curves is not None:
    keys = jax.random.split(jax.random.PRNGKey(0), len(walkers.states))
    controllers_lib.with_curves(jax.eval_shape(jax.vmap(controller.init), keys), curves)
  t0 = time.perf_counter()
  chunk_s: list[float] = []
  recorded = _record(
    name, controller, walkers, config, model, latent, progress, chunk_s, mpc_params, curves
  )
  return _assemble(name, walkers, config, recorded, latent, t0, chunk_s)


def run_host(
  name: str,
  prosthesis: HostProsthesis,
  walkers: Walkers,
  config: ClosedLoopConfig,
  progress: bool = True,
) -> ClosedLoopRun:
  """:func:`run` for a controller that runs on the host in NumPy (a :class:`HostProsthesis`,
  e.g. the exported device runtime: ``mpipjax.eval.device_loop``), in the MuJoCo engine:
  the same walkers, recording, stride cutting and fall handling, so its result enters the same
  metrics as every Table 1 row. No forecasts or MPC log are recorded."""
  if config.engine != "mujoco":
    raise ValueError(
      f"config.engine: a host (NumPy) controller walks in the MuJoCo engine, got {config.engine!r}"
    )
  t0 = time.perf_counter()
  res = _walk(name, prosthesis, walkers, config, progress)
  recorded = (
    res.channel_names,
    np.asarray(res.channels, np.float64),
    res.time_alive,
    res.fell,
    res.commands,
    None,
    None,
    None,
  )
  return _assemble(name, walkers, config, recorded, (), t0, list(res.chunk_s))


def _walk(name, prosthesis, walkers: Walkers, config: ClosedLoopConfig, progress: bool):
  """One engine run of every walker under `prosthesis`, its channels recorded (what
  :func:`run` and :func:`run_host` share)."""
  engine = engine_for(walkers, config)
  show = engines.progress_printer(name, config.duration) if progress else None
  n = len(walkers.states)
  res = engine.run(
    walkers.params,
    walkers.states,
    prosthesis=prosthesis,
    channels=True,
    progress=show,
    noise_index=np.arange(n) % (n // walkers.copies),
  )
  assert res.channels is not None and res.commands is not None
  return res


def _assemble(name, walkers, config, recorded, latent, t0, chunk_s) -> ClosedLoopRun:
  """The :class:`ClosedLoopRun` of one walk's recording (:func:`_record`'s tuple): fallen
  walkers' samples frozen, strides cut on the prosthetic foot's load."""
  names, values, time_alive, fell, commands, forecasts, velocity, mpc_log = recorded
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
    float(walkers.tm.sensors.total_weight / world_lib.GRAVITY),
    time.perf_counter() - t0,
    tuple(chunk_s),
    mpc_log,
  )


def engine_for(walkers: Walkers, config: ClosedLoopConfig):
  """The engine ``config.engine`` of ``walkers``' world for ``config``'s walks, built once per
  population and setting (kept in ``walkers.engines``: an MJX engine compiles its programs
  once, and every controller of a comparison reuses them)."""
  key = (config.engine, config.duration, config.chunk_seconds, config.threads, config.noise)
  if key not in walkers.engines:
    rc = RolloutConfig(
      duration=config.duration,
      control_dt=walkers.control_dt,
      noise=config.noise.for_population(config.seed),
    )
    kwargs: dict = {"nthread": config.threads}
    if config.engine == "mjx":
      kwargs["chunk_seconds"] = config.chunk_seconds
    walkers.engines[key] = engines.make(config.engine, walkers.tm, rc, **kwargs)
  return walkers.engines[key]


def _prosthesis_fns(walkers: Walkers, controller: Controller, model, latent: tuple):
  """The engine-side step and record functions of ``controller`` reading ``model``'s channels
  and its jitted batched init, made once per (controller, model, latent) and population
  (``walkers.engines`` keeps them and the objects they were made for): an engine compiles one
  program per function, so the next run of the same controller reuses them."""
  key = ("prosthesis", id(controller), id(model), latent)
  hit = walkers.engines.get(key)
  if hit is not None and hit[0] is controller and hit[1] is model:
    return hit[2], hit[3], hit[4]
  obs_index, obs_mask = _observation_map(model)
  take, mask = jnp.asarray(np.maximum(obs_index, 0)), jnp.asarray(obs_mask)
  dtype = model.weight_mean.dtype if model is not None else jnp.float32

  def step(c, observed):
    obs = jnp.where(mask, observed[take], jnp.nan).astype(dtype)
    c, cmd, _ = controller.step(c, obs, mask)
    return c, cmd[0]

  fc = _forecast_fn(model, latent)
  shapes = jax.eval_shape(controller.init, jax.random.PRNGKey(0))
  logs = isinstance(shapes, FilterControllerState) and shapes.log is not None  # an mpip's
  record = None
  if fc is not None or logs:

    def record(c):
      parts = []
      if fc is not None:
        f, v = fc(c)
        parts += [f.reshape(-1), v.reshape(1)]
      if logs:
        parts.append(controllers_lib.mpip_log_vector(c.log))
      return jnp.concatenate(parts)

  init = jax.jit(jax.vmap(controller.init))  # one program for every run of the controller
  walkers.engines[key] = (controller, model, step, record, init)
  return step, record, init


def _record(
  name, controller, walkers, config, model, latent, progress, chunk_s, mpc_params=None, curves=None
):
  """Walk ``controller`` on every walker: (names, values (n, T, C), time_alive, fell, commands
  (n, T), forecasts (n, T, L, A) or None, phase velocity (n, T) or None, MPC log or None)."""
  engine_for(walkers, config)  # built (and cached) outside the x64 context, as before
  step, record, init_fn = _prosthesis_fns(walkers, controller, model, tuple(latent))
  # The MJX engine runs in float64 (its controller state is made there too, as its program
  # will see it); the MuJoCo engine in the caller's precision.
  x64 = jax.enable_x64(True) if config.engine == "mjx" else contextlib.nullcontext()
  with x64:
    init = _with_settings(
      init_fn(controller_keys(walkers, config.seed + 7)),
      mpc_params,
      curves,
    )
  if not isinstance(init, FilterControllerState):
    record = None
  prosthesis = ControlledProsthesis(init, step, config.prosthesis_every, record)
  with x64:
    res = _walk(name, prosthesis, walkers, config, progress)
  chunk_s.extend(res.chunk_s)
  n, t_len = res.channels.shape[:2]
  forecasts = velocity = mpc_log = None
  if res.records is not None:
    n_l, n_a = len(latent), len(FORECAST_AHEAD)
    extra = np.asarray(res.records, np.float64)
    n_fc = n_l * n_a + 1 if model is not None and n_l else 0  # forecasts and phase velocity
    if n_fc:
      forecasts = extra[:, :, : n_l * n_a].reshape(n, t_len, n_l, n_a)
      velocity = extra[:, :, n_l * n_a]
    if extra.shape[-1] > n_fc:  # an mpip controller's log follows
      mpc_log = controllers_lib.mpip_log_dict(
        extra[:, :, n_fc:], _term_names(extra.shape[-1] - n_fc)
      )
  values = np.asarray(res.channels, np.float64)
  return (
    res.channel_names,
    values,
    res.time_alive,
    res.fell,
    res.commands,
    forecasts,
    velocity,
    mpc_log,
  )


def _term_names(width: int) -> tuple[str, ...]:
  """The cost's term names of an MPIP log vector of `width` numbers: the built-in terms, then
  user terms (whose names the record does not carry: "user_0", ...)."""
  n_terms = (width - len(controllers_lib.MPIP_LOG_SCALARS)) // 2
  extra = n_terms - len(costs_lib.BUILTIN_TERMS)
  return costs_lib.BUILTIN_TERMS[:n_terms] + tuple(f"user_{i}" for i in range(max(extra, 0)))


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
