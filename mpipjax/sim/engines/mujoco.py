"""The plain-MuJoCo engine: many ``MjData`` stepped in threads by ``mujoco.rollout``, the JAX
walker step vmapped over walkers once per control step. The engine the walker was tuned on;
suits CPUs.

A prosthesis controller (:class:`~mpipjax.sim.prosthesis.ControlledProsthesis`) is vmapped and
jitted once and called from the host at its ticks; its observed channels are computed from each
walker's physics state (``mj_forward`` per walker, then one jitted channel program).
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mpipjax.sim import sensors as sensors_lib
from mpipjax.sim import step as step_lib
from mpipjax.sim import walker as walker_lib
from mpipjax.sim.prosthesis import ControlledProsthesis, HostProsthesis, StrideOffsetPolicy
from mpipjax.sim.step import RolloutConfig, RolloutResult
from mpipjax.sim.world import World

__all__ = ["ChannelReader", "MujocoEngine"]

_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS

# Jitted programs shared by the engines, readers and runs of one world object or controller step
# (a new engine, reader or run would otherwise trace and compile them again: ~5 s per engine on a
# CPU). Keyed by the object's identity and the settings the program closes over; the entry keeps
# its object alive, so an identity is never reused while it is cached.
_PROGRAMS: OrderedDict = OrderedDict()
_PROGRAMS_KEPT = 16


def _shared(anchor, key: tuple, build: Callable):
  """``build()``'s programs for the object ``anchor`` and ``key``, built once (the least
  recently used of :data:`_PROGRAMS_KEPT` entries dropped)."""
  full = (id(anchor),) + key
  hit = _PROGRAMS.get(full)
  if hit is not None and hit[0] is anchor:
    _PROGRAMS.move_to_end(full)
    return hit[1]
  programs = build()
  _PROGRAMS[full] = (anchor, programs)
  while len(_PROGRAMS) > _PROGRAMS_KEPT:
    _PROGRAMS.popitem(last=False)
  return programs


class ChannelReader:
  """Sensor channels of many plain-MuJoCo physics states (one jitted channel program).

  ``dtype``: the channel math's float type (None: JAX's default, float64 under x64).
  ``nthread``: threads of :meth:`walkers` (default: every CPU).

  Readings are ``mj_forward`` passes on one ``MjData`` in the order given, and the constraint
  solver of each starts from the last one's accelerations (``qacc_warmstart``), which moves the
  contact forces at the solver's tolerance. :meth:`reset` starts afresh, so that a run does not
  depend on what was read before it; :meth:`walkers` reads each walker's series from a fresh
  solver state, so that a walker's channels depend on its own states only.
  """

  def __init__(self, world: World, dtype=jnp.float32, nthread: int | None = None):
    self.dtype = dtype
    self.m = world.model
    self.slay = sensors_lib.sensor_layout(world.model, world.model_config)
    self.d = mujoco.MjData(self.m)
    self.nthread = max(1, int(nthread or os.cpu_count() or 1))
    self._datas: list[mujoco.MjData] = []  # one per thread of :meth:`walkers`
    slay = self.slay
    self._observed, self._all = _shared(
      world,
      ("channels",),
      lambda: (
        jax.jit(jax.vmap(lambda x: sensors_lib.compute_observed(x, slay))),
        jax.jit(jax.vmap(lambda x: sensors_lib.compute(x, slay))),
      ),
    )
    self.channels = sensors_lib.channels(slay)
    self.names = tuple(c[0] for c in self.channels)
    self.observed_names = tuple(c[0] for c in sensors_lib.OBSERVED)

  def reset(self) -> None:
    """Forget the previous readings (the solver's warm start)."""
    mujoco.mj_resetData(self.m, self.d)

  def _inputs(self, states, ctrls, observed_only: bool = False, d: mujoco.MjData | None = None):
    x = sensors_lib.inputs_from_mujoco_states(
      self.m, self.d if d is None else d, self.slay, states, ctrls, _STATE, observed_only
    )
    # NumPy arrays straight into the jitted program (an eager jnp.asarray per field cost more
    # than the channel math); a dtype is converted by NumPy, rounding as XLA would
    dtype = None if self.dtype is None else np.dtype(self.dtype)
    return jax.tree.map(lambda a: np.asarray(a, dtype), x)

  def observed(self, states, ctrls) -> np.ndarray:
    """``(n, nstate), (n, nu) -> (n, n_observed)``: observed + control channels."""
    return np.asarray(self._observed(self._inputs(states, ctrls, True)), np.float64)

  def all(self, states, ctrls, chunk: int = 512) -> np.ndarray:
    """``(N, nstate), (N, nu) -> (N, C)``: every channel, in chunks of one compiled shape."""
    return self._all_on(self.d, states, ctrls, chunk)

  def _all_on(self, d: mujoco.MjData, states, ctrls, chunk: int, pad: bool = False) -> np.ndarray:
    parts = []
    for i in range(0, len(states), chunk):
      batch = self._inputs(states[i : i + chunk], ctrls[i : i + chunk], d=d)
      n = len(states[i : i + chunk])
      if n < chunk and (pad or len(states) > chunk):  # pad: one compiled shape
        batch = jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], chunk - n, 0)]), batch)
      parts.append(np.asarray(self._all(batch), np.float64)[:n])
    return np.concatenate(parts, 0)

  def walkers(self, states, ctrls, chunk: int = 512) -> list[np.ndarray]:
    """Every channel of each walker's series: ``states[j] (T_j, nstate), ctrls[j] (T_j, nu) ->
    [(T_j, C)]``.

    Each walker is read in time order from a fresh solver state (``reset`` and then
    :meth:`all` on it alone: the same numbers), on its own ``MjData``; walkers run in
    ``nthread`` threads (MuJoCo's calls release the GIL; the NumPy gathering between them
    does not), so the result does not depend on the thread count or on the other walkers. The
    threads run under the caller's ``jax.enable_x64`` setting (a thread-local context), and a
    series shorter than ``chunk`` is padded to it (one compiled program for any length).
    """
    from concurrent.futures import ThreadPoolExecutor

    if len(states) != len(ctrls):
      raise ValueError(
        f"states, ctrls: expected one series per walker, got {len(states)} and {len(ctrls)}"
      )
    if len(states) == 0:
      return []
    nthread = min(self.nthread, len(states))
    while len(self._datas) < nthread:
      self._datas.append(mujoco.MjData(self.m))
    free = list(self._datas[:nthread])
    x64 = bool(jax.config.read("jax_enable_x64"))  # the caller's (a context is thread-local)

    def read(j: int) -> np.ndarray:
      d = free.pop()  # list.pop is atomic: each running task holds its own MjData
      try:
        mujoco.mj_resetData(self.m, d)
        with jax.enable_x64(x64):
          return self._all_on(d, states[j], ctrls[j], chunk, pad=True)
      finally:
        free.append(d)

    if nthread == 1:
      return [read(j) for j in range(len(states))]
    with ThreadPoolExecutor(nthread) as pool:
      return list(pool.map(read, range(len(states))))


# A controller state larger than this per walker is stepped one walker at a time (one jitted
# single-walker program in a loop) rather than vmapped over the walkers. Measured on a 2-core
# CPU with the Table 1 MPIP controller (2,377 ensemble members, 1.4 MB of float32 ensemble per
# walker): 8 walkers vmapped 56-69 ms a tick, one at a time 8 x 3.3 ms, because the vmapped
# program's [8, 2377, 150] passes run out of cache. The two orders round the float32 matrix
# products differently (a loop step is bit for bit the single-walker step, not the vmapped one).
PER_WALKER_BYTES = 1 << 20


def state_bytes_per_walker(init) -> float:
  """The bytes of a batched controller state ``init`` per walker (its leading axis)."""
  leaves = jax.tree.leaves(init)
  n = np.shape(leaves[0])[0] if leaves and np.ndim(leaves[0]) else 1
  return sum(x.dtype.itemsize * np.size(x) for x in leaves) / max(n, 1)  # typed keys too


class _HostController:
  """A :class:`ControlledProsthesis` called from the host at its ticks: vmapped over the
  walkers, or one walker at a time where its state exceeds :data:`PER_WALKER_BYTES`."""

  def __init__(self, p: ControlledProsthesis, reader: ChannelReader):
    self.p, self.reader = p, reader
    self.looped = state_bytes_per_walker(p.init) > PER_WALKER_BYTES
    wrap = (lambda f: f) if self.looped else jax.vmap
    self._step, self._record = _shared(
      p.step,
      ("controller", p.record, self.looped),
      lambda: (jax.jit(wrap(p.step)), None if p.record is None else jax.jit(wrap(p.record))),
    )
    if self.looped:
      n = np.shape(jax.tree.leaves(p.init)[0])[0]
      self.states = [jax.tree.map(lambda x, j=j: x[j], p.init) for j in range(n)]
    else:
      self.state = p.init
    self.command: np.ndarray | None = None
    self.record: np.ndarray | None = None  # of the state after the last tick
    self.calls = 0

  def __call__(self, states, ctrls) -> np.ndarray:
    if self.calls % self.p.every == 0:
      observed = jnp.asarray(self.reader.observed(states, ctrls))
      if self.looped:
        rows = np.asarray(observed)  # the vmapped path's dtype, one row per walker
        cmds = []
        for j, row in enumerate(rows):
          self.states[j], cmd = self._step(self.states[j], row)
          cmds.append(cmd)
        self.command = np.asarray(jnp.stack(cmds), np.float64).reshape(-1)
        if self._record is not None:
          self.record = np.stack([np.asarray(self._record(s)) for s in self.states])
      else:
        self.state, cmd = self._step(self.state, observed)
        self.command = np.asarray(cmd, np.float64).reshape(-1)
        if self._record is not None:
          self.record = np.asarray(self._record(self.state))
    self.calls += 1
    assert self.command is not None
    return self.command


class _HostCallback:
  """A :class:`HostProsthesis` (NumPy) called at its ticks, as :class:`_HostController`."""

  def __init__(self, p: HostProsthesis, reader: ChannelReader):
    self.p, self.reader = p, reader
    self.command: np.ndarray | None = None
    self.record = None
    self.calls = 0

  def __call__(self, states, ctrls) -> np.ndarray:
    if self.calls % self.p.every == 0:
      observed = np.asarray(self.reader.observed(states, ctrls), np.float64)
      cmd = np.asarray(self.p.step(observed), np.float64).reshape(-1)
      if cmd.shape != (observed.shape[0],):
        raise ValueError(
          f"prosthesis.step: expected {observed.shape[0]} offsets (one per walker), got "
          f"shape {cmd.shape}"
        )
      self.command = cmd
    self.calls += 1
    assert self.command is not None
    return self.command


class MujocoEngine:
  """Closed-loop rollouts of many walkers: plain MuJoCo in threads + the vmapped JAX walker.

  Args:
    world: the compiled world (:func:`mpipjax.sim.world.make_world`).
    rollout_config: duration, control period, fall criterion.
    nthread: MuJoCo threads (default: every CPU).
  """

  name = "mujoco"

  def __init__(
    self,
    world: World,
    rollout_config: RolloutConfig = RolloutConfig(),
    nthread: int | None = None,
  ):
    self.world = world
    self.rc = rollout_config
    self.nsub = step_lib.control_substeps(world, rollout_config)
    self.nthread = nthread or max(1, (os.cpu_count() or 1))
    self.datas = [mujoco.MjData(world.model) for _ in range(self.nthread)]
    self.wc = step_lib.walker_config(world, rollout_config)
    noise, wc = rollout_config.noise, self.wc
    self._init, self._step = _shared(
      world,
      ("walker", wc, noise, rollout_config.frontal_assist),
      lambda: (
        jax.jit(jax.vmap(step_lib.walker_init(world, wc, noise))),
        jax.jit(jax.vmap(step_lib.walker_step(world, wc, noise, rollout_config.frontal_assist))),
      ),
    )
    self._reader: ChannelReader | None = None

  @property
  def reader(self) -> ChannelReader:
    """The channel reader of this engine's world (built on first use)."""
    if self._reader is None:
      self._reader = ChannelReader(self.world, nthread=self.nthread)
    return self._reader

  def run(
    self,
    params: walker_lib.WalkerParams,
    states: np.ndarray,
    prosthesis=None,
    log: bool = False,
    on_step=None,
    channels: bool = False,
    progress: Callable[[float, np.ndarray], None] | None = None,
    noise_index=None,
  ) -> RolloutResult:
    """Roll out walkers from physics ``states`` (n, nstate) with batched ``params`` (leading n).

    Args:
      params: walker parameters with a leading walker axis.
      states: full-physics states (``mjSTATE_FULLPHYSICS``), one row per walker.
      prosthesis: see :mod:`mpipjax.sim.prosthesis` (None, constant offsets (n,), a
        :class:`StrideOffsetPolicy`, a :class:`ControlledProsthesis` or a
        :class:`HostProsthesis`, e.g. the exported NumPy runtime).
      log: keep per-step sensordata, ctrl, qpos and state (for demonstrations).
      on_step: ``on_step(t, sensordata, state, ctrl, alive)`` after every control step.
      channels: compute every sensor channel of the state after each control step.
      progress: ``progress(t, alive)`` after every control step (e.g. :func:`progress_printer`).
      noise_index: (n,) walker ``j`` meets the motor and sensory noise (``rollout_config.noise``)
        of walker ``noise_index[j]`` (default ``j``): copies of one population give their copies
        the same indices to meet the same noise.

    Fallen walkers stop being stepped; their state stays as it was at the fall.
    """
    from mujoco import rollout as mj_rollout

    w, m = self.world, self.world.model
    states = np.asarray(states, np.float64)
    n = step_lib.check_states(states, m)
    sd0 = step_lib.read_starts(w, states).sensordata
    params = step_lib.walker_params32(params)
    keys = step_lib.noise_keys(self.rc, n, noise_index)
    wstate = self._init(params, jnp.asarray(sd0, jnp.float32), jnp.asarray(keys))
    policy = None
    controller: _HostController | _HostCallback | None = None
    const = np.zeros(n)
    if isinstance(prosthesis, StrideOffsetPolicy):
      policy = prosthesis
      policy.reset(n)
    elif isinstance(prosthesis, ControlledProsthesis):
      prosthesis.check(n)
      controller = _HostController(prosthesis, self.reader)
    elif isinstance(prosthesis, HostProsthesis):
      prosthesis.check()
      controller = _HostCallback(prosthesis, self.reader)
    elif prosthesis is not None:
      const = step_lib.constant_offsets(prosthesis, n)
    if controller is not None or channels:
      self.reader.reset()
    rc = self.rc
    alive = np.ones(n, bool)
    t_alive = np.full(n, rc.duration)
    nq, nv, na = m.nq, m.nv, m.na
    x0 = states[:, 1 + w.layout.root_x_qpos].copy()  # state = [time, qpos, qvel, act, ...]
    dist = np.zeros(n)
    effort = np.zeros(n)
    strikes = np.zeros(n, np.int64)
    strike_times: list[list[float]] = [[] for _ in range(n)]
    prev_contact = np.full(n, step_lib.strike_leg(w) == 1)
    hs = np.zeros(n, bool)
    last_strike = np.full(n, -1.0)
    keep_states = log or channels
    logs: dict[str, list[np.ndarray]] = {"sensordata": [], "ctrl": [], "qpos": [], "state": []}
    commands, records = [], []
    sd = sd0
    state = states.copy()
    ctrl = np.zeros((n, m.nu))
    qx = 1 + w.layout.root_x_qpos
    with mj_rollout.Rollout(nthread=self.nthread) as ro:
      for k in range(rc.steps):
        t = k * rc.control_dt
        if policy is not None:
          off = np.asarray(policy(t, hs), float)
        elif controller is not None:
          off = controller(state, ctrl)
          if controller.record is not None:
            records.append(controller.record)
        else:
          off = const
        commands.append(np.array(off, np.float64))
        wstate, ctrl_j, eff = self._step(
          params, wstate, np.asarray(sd, np.float32), np.asarray(off, np.float32)
        )
        ctrl = np.asarray(ctrl_j, np.float64)
        live = np.nonzero(alive)[0]
        out_state, out_sd = ro.rollout(
          m, self.datas, state[live], ctrl[live, None, :], nstep=self.nsub
        )
        state[live] = out_state[:, -1]
        sd = sd.copy()
        sd[live] = out_sd[:, -1]
        if keep_states:
          logs["sensordata"].append(sd.astype(np.float32))
          logs["ctrl"].append(ctrl.astype(np.float32))
          logs["qpos"].append(state[:, 1 : 1 + nq].astype(np.float32))
          logs["state"].append(state.copy())
        q = state[:, 1 : 1 + nq]
        bad = step_lib.fell(
          q, state[:, 1 + nq : 1 + nq + nv], state[:, 1 + nq + nv : 1 + nq + nv + na], w, rc, np
        )
        t_next = t + rc.control_dt
        newly = alive & bad
        t_alive[newly] = t_next
        alive &= ~bad
        dist = np.where(alive, state[:, qx] - x0, dist)
        effort += np.where(alive, np.asarray(eff), 0.0)
        hs, prev_contact = step_lib.heel_strike(sd, prev_contact, last_strike, t_next, alive, w, np)
        last_strike = np.where(hs, t_next, last_strike)
        strikes += hs
        for j in np.nonzero(hs)[0]:
          strike_times[j].append(t_next)
        if on_step is not None:
          on_step(t_next, sd, state, ctrl, alive)
        if progress is not None:
          progress(t_next, alive)
        if not alive.any():
          break
    steps_alive = np.maximum(t_alive / rc.control_dt, 1)
    stacked = {k: np.stack(v, 1) for k, v in logs.items()} if keep_states else {}
    values: np.ndarray | None = None
    names: tuple[str, ...] = ()
    if channels:
      # each walker on a fresh solver state, the walkers in threads
      values = np.stack(self.reader.walkers(stacked["state"], stacked["ctrl"]), 0)
      names = self.reader.names
    return RolloutResult(
      t_alive,
      dist,
      ~alive,
      effort / steps_alive,
      strikes,
      strike_times,
      stacked if log else None,
      np.stack(commands, 1),
      np.stack(records, 1) if records else None,
      values,
      names,
    )
