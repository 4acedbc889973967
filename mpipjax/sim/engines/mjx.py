"""The MJX engine: :class:`~mpipjax.sim.engines.mujoco.MujocoEngine`'s rollouts as one batched,
jitted MJX program per chunk, sharded over every visible device: thousands of walkers on a GPU.

The same world (walker sensors included: MJX computes them), the same control step
(:mod:`mpipjax.sim.step`: walker step from the sensors of the last physics step, then
``control_dt / timestep`` physics steps with that ctrl, then the fall check, distance, effort and
heel strike) and the same :class:`~mpipjax.sim.step.RolloutResult`. Physics runs in float64
(``jax.enable_x64``; in float32 MJX the tuned walkers fall), the walker in float32 as in the
MuJoCo engine. A chunk of ``chunk_seconds`` of control steps is one ``lax.scan``; the host loops
over chunks and stops once every walker has fallen.

The prosthesis runs inside the program: a :class:`~mpipjax.sim.prosthesis.StrideOffsetPolicy`
(its random offsets drawn by ``jax.random``, so they differ from the NumPy policy's draws but not
in distribution) or a :class:`~mpipjax.sim.prosthesis.ControlledProsthesis`, whose ticks are a
``lax.cond`` on the (unbatched) step counter and whose observations are the observed channels of
one ``mjx.forward`` of the state after each control step, as the MuJoCo engine computes them.
The walker's motor and sensory noise (``RolloutConfig.noise``) is drawn by the walker step
itself, from the same keys in both engines: the same draws, not only the same distribution.

A fallen walker is stepped on from its (benign) start, not from the fall, whose contacts would
keep the batch's constraint solver at its iteration limit; its readings freeze. The batch is
padded (copies of the first walker, results dropped) to a multiple of the device count, or to
``batch_size`` so that batches of different sizes share one compiled program.

Set the XLA CPU scheduler flag before JAX starts (:func:`mpipjax.xla_flags.configure`; the
``mpipjax`` command does): with XLA CPU's concurrency-optimized scheduler, batched MJX programs of
32 or more walkers can hang on a 2-core machine.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mpipjax import parallel, xla_flags
from mpipjax.sim import sensors as sensors_lib
from mpipjax.sim import step as step_lib
from mpipjax.sim import walker as walker_lib
from mpipjax.sim.prosthesis import ControlledProsthesis, HostProsthesis, StrideOffsetPolicy
from mpipjax.sim.step import RolloutConfig, RolloutResult
from mpipjax.sim.world import World

__all__ = ["MjxEngine"]


def _where_walkers(pred, a, b):
  """Leafwise ``where(pred[walker], a, b)`` over batched pytrees."""
  return jax.tree_util.tree_map(
    lambda x, y: jnp.where(jnp.reshape(pred, (-1,) + (1,) * (jnp.ndim(x) - 1)), x, y), a, b
  )


def _strong(x):
  """``x`` with a strong dtype (a weak-typed array or Python scalar made strong; others as is)."""
  if isinstance(x, (bool, int, float)) or getattr(x, "weak_type", False):
    return jnp.asarray(x, dtype=jnp.asarray(x).dtype)
  return x


class MjxEngine:
  """Closed-loop rollouts of many walkers as one MJX program per chunk.

  Args:
    world: the compiled world.
    rollout_config: duration, control period, fall criterion.
    chunk_seconds: simulated seconds per jitted chunk (the largest divisor of the rollout's
      control steps not above it).
    nthread: ignored (the MuJoCo engine's signature).
    batch_size: pad every batch to this many walkers (None: to a multiple of the devices).
    mesh: the device mesh (default: every visible device, ``parallel.batch_mesh``).
  """

  name = "mjx"

  def __init__(
    self,
    world: World,
    rollout_config: RolloutConfig = RolloutConfig(),
    chunk_seconds: float = 2.0,
    nthread: int | None = None,
    batch_size: int | None = None,
    mesh: jax.sharding.Mesh | None = None,
  ):
    del nthread
    from mujoco import mjx

    if batch_size is not None and not (
      isinstance(batch_size, (int, np.integer)) and batch_size >= 1
    ):
      raise ValueError(f"batch_size: must be None or an int >= 1, got {batch_size!r}")
    if not (chunk_seconds > 0 and math.isfinite(chunk_seconds)):
      raise ValueError(f"chunk_seconds: must be a finite number > 0, got {chunk_seconds!r}")
    if not xla_flags.configure() and jax.default_backend() == "cpu":
      warnings.warn(
        "XLA CPU's concurrency-optimized scheduler is on (JAX started before "
        "mpipjax.xla_flags.configure() was called, or XLA_FLAGS turns it on): batched MJX "
        "rollouts of 32 or more walkers can hang; call mpipjax.xla_flags.configure() before "
        f"using JAX, or start Python with XLA_FLAGS={xla_flags.CPU_SCHEDULER_FLAG}=false",
        RuntimeWarning,
        stacklevel=2,
      )
    self.world, self.rc = world, rollout_config
    self.batch_size = batch_size
    self.mesh = parallel.batch_mesh() if mesh is None else mesh
    self.nsub = step_lib.control_substeps(world, rollout_config)
    want = max(1, int(round(chunk_seconds / rollout_config.control_dt)))
    steps = rollout_config.steps
    # the largest chunk <= chunk_seconds that divides the rollout (one compiled program)
    self.chunk = max(c for c in range(1, min(want, steps) + 1) if steps % c == 0)
    self.wc = step_lib.walker_config(world, rollout_config)
    self.slay = sensors_lib.sensor_layout(world.model, world.model_config)
    self.channel_names = tuple(c[0] for c in sensors_lib.channels(self.slay))
    with jax.enable_x64(True):
      self.mx = mjx.put_model(world.model, impl="jax")
      d0 = mjx.make_data(self.mx, impl="jax")
      # Under x64 mjx.step returns some int fields as int64 where make_data has int32: cast to
      # the step's output types so that the scan carry keeps one type.
      shapes = jax.eval_shape(lambda d: mjx.step(self.mx, d), d0)
      self._d0 = jax.tree_util.tree_map(lambda x, s: jnp.asarray(x, s.dtype), d0, shapes)
    self._init = jax.jit(jax.vmap(step_lib.walker_init(world, self.wc, rollout_config.noise)))
    self._programs: dict = {}  # compiled chunks, keyed by what the prosthesis runs

  # ---- the program ------------------------------------------------------------------------
  def _sense(self, d, channels: bool):
    """Observed (and, with ``channels``, every) channel of one walker after ``mjx.forward``."""
    x = sensors_lib.inputs_from_mjx(self.mx, d, self.slay, postconstraint=channels)
    obs = sensors_lib.compute_observed(x, self.slay)
    return obs, (sensors_lib.compute(x, self.slay) if channels else None)

  def _first_sense(self, channels: bool):
    """The jitted, walker-mapped :meth:`_sense` of the start states (compiled once)."""
    key = ("sense", channels)
    if key not in self._programs:
      self._programs[key] = jax.jit(jax.vmap(lambda d: self._sense(d, channels)))
    return self._programs[key]

  def _program(self, kind: str, controller: ControlledProsthesis | None, channels: bool, trace):
    fns = None if controller is None else (controller.step, controller.record)
    key = (kind, fns, channels, trace)
    if key not in self._programs:
      self._programs[key] = jax.jit(self._make_chunk(kind, controller, channels, trace))
    return self._programs[key]

  def _make_chunk(self, kind, controller, channels: bool, trace: bool):
    from mujoco import mjx

    w, rc, mx, nsub, dt = self.world, self.rc, self.mx, self.nsub, self.rc.control_dt
    qx = w.layout.root_x_qpos
    walker_step = step_lib.walker_step(w, self.wc, rc.noise, rc.frontal_assist)
    sense = jax.vmap(lambda d: self._sense(mjx.forward(mx, d), channels))

    def physics(d, ctrl):
      d = d.replace(ctrl=ctrl)
      return jax.lax.fori_loop(0, nsub, lambda _, d: mjx.step(mx, d), d)

    def command(c, k, t):
      if kind == "policy":
        off, pol = StrideOffsetPolicy.jax_step(c["pol"], t, c["hs"])
        return off, dict(c, pol=pol)
      if kind == "controller":
        assert controller is not None

        def tick(c):
          p, cmd = jax.vmap(controller.step)(c["pstate"], c["obs"])
          return p, jnp.reshape(cmd, (-1,)).astype(jnp.float64)

        p, cmd = jax.lax.cond(k % controller.every == 0, tick, lambda c: (c["pstate"], c["cmd"]), c)
        return cmd, dict(c, pstate=p, cmd=cmd)
      return c["const"], c

    def chunk(params, carry, k0):
      def body(c, k):
        t = k * dt
        off, c = command(c, k, t)
        wstate, ctrl, eff = jax.vmap(walker_step)(
          params, c["wstate"], c["sd"].astype(jnp.float32), off.astype(jnp.float32)
        )
        ctrl = ctrl.astype(jnp.float64)
        d1 = jax.vmap(physics)(c["d"], ctrl)
        alive = c["alive"]
        keep = lambda new, old: _where_walkers(alive, new, old)
        sd = keep(d1.sensordata, c["sd"])
        bad = step_lib.fell(d1.qpos, d1.qvel, d1.act, w, rc)
        t_next = t + dt
        t_alive = jnp.where(alive & bad, t_next, c["t_alive"])
        alive = alive & ~bad
        d = _where_walkers(alive, d1, c["d_start"])
        q = jnp.where(alive[:, None], d1.qpos, c["q"])
        hs, contact = step_lib.heel_strike(sd, c["prev"], c["last"], t_next, alive, w)
        c = dict(
          c,
          d=d,
          q=q,
          sd=sd,
          wstate=wstate,
          alive=alive,
          t_alive=t_alive,
          dist=jnp.where(alive, q[:, qx] - c["x0"], c["dist"]),
          effort=c["effort"] + jnp.where(alive, eff, 0.0),
          strikes=c["strikes"] + hs,
          hs=hs,
          prev=contact,
          last=jnp.where(hs, t_next, c["last"]),
          time=jnp.where(alive, d1.time, c["time"]),
        )
        out = dict(alive=alive, hs=hs, command=off)
        if kind == "controller" or channels:
          obs, chans = sense(d1)
          if kind == "controller":
            c["obs"] = keep(obs, c["obs"])
          if channels:
            c["chans"] = keep(chans, c["chans"])
            out["channels"] = c["chans"]
        if kind == "controller" and controller.record is not None:
          out["record"] = jax.vmap(controller.record)(c["pstate"])
        if trace:
          out.update(sd=sd, state=jnp.concatenate([c["time"][:, None], q], 1), ctrl=ctrl)
        return c, out

      return jax.lax.scan(body, carry, k0 + jnp.arange(self.chunk))

    return chunk

  # ---- the host loop ----------------------------------------------------------------------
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
    """As :meth:`MujocoEngine.run` (``log`` unsupported; ``state`` in ``on_step`` is
    ``[time, qpos]``, and ``on_step`` is called for every control step after each chunk).
    ``progress(t, alive)`` is called after each chunk."""
    if log:
      raise ValueError(
        "log: the MJX engine keeps no logs; use the MuJoCo engine for demonstrations"
      )
    m = self.world.model
    states = np.asarray(states, np.float64)
    n = step_lib.check_states(states, m)
    if self.batch_size is not None and n > self.batch_size:
      raise ValueError(f"states: {n} walkers exceed the engine's batch_size {self.batch_size}")
    size = self.batch_size or n
    size = -(-size // self.mesh.devices.size) * self.mesh.devices.size
    kind, start, controller = "const", {}, None
    if isinstance(prosthesis, HostProsthesis):
      raise ValueError(
        "prosthesis: a HostProsthesis (a NumPy controller, e.g. an exported file) runs on the "
        "host between steps; use the MuJoCo engine (eval.engine = 'mujoco')"
      )
    if isinstance(prosthesis, StrideOffsetPolicy):
      kind = "policy"
      mask = np.ones(n, bool) if prosthesis.mask is None else prosthesis.mask
      if mask.shape != (n,):
        raise ValueError(f"prosthesis.mask: expected shape ({n},), got {mask.shape}")
      with jax.enable_x64(True):
        start["pol"] = prosthesis.with_mask(parallel.pad_to(mask, size)).jax_start(size)
    elif isinstance(prosthesis, ControlledProsthesis):
      prosthesis.check(n)
      kind, controller = "controller", prosthesis
      start["pstate"] = parallel.pad_to(prosthesis.init, size)
    else:
      const = np.zeros(n) if prosthesis is None else step_lib.constant_offsets(prosthesis, n)
      start["const"] = parallel.pad_to(const, size)
    keys = parallel.pad_to(step_lib.noise_keys(self.rc, n, noise_index), size)
    states = parallel.pad_to(states, size)
    params = parallel.pad_to(
      walker_lib.WalkerParams(
        np.broadcast_to(params.reflex, (n,) + np.shape(params.reflex)[-2:]),
        np.broadcast_to(params.init, (n,) + np.shape(params.init)[-1:]),
      ),
      size,
    )
    s0 = step_lib.read_starts(self.world, states)
    params = step_lib.walker_params32(params)
    wstate = self._init(params, jnp.asarray(s0.sensordata, jnp.float32), jnp.asarray(keys))
    trace = on_step is not None
    program = self._program(kind, controller, channels, trace)
    leg = step_lib.strike_leg(self.world)
    rc = self.rc
    t_axis = np.arange(1, rc.steps + 1) * rc.control_dt
    outs: dict[str, list] = {}
    chunk_s = []
    with jax.enable_x64(True):
      dx = jax.vmap(lambda q_, v_, a_, t_: self._d0.replace(qpos=q_, qvel=v_, act=a_, time=t_))(
        *(jnp.asarray(x) for x in (s0.qpos, s0.qvel, s0.act, s0.time))
      )
      carry = dict(
        d=dx,
        d_start=dx,
        q=dx.qpos,
        time=dx.time,
        sd=jnp.asarray(s0.sensordata),
        wstate=wstate,
        alive=jnp.ones(size, bool),
        t_alive=jnp.full(size, rc.duration),
        x0=jnp.asarray(states[:, 1 + self.world.layout.root_x_qpos]),
        dist=jnp.zeros(size),
        effort=jnp.zeros(size),
        strikes=jnp.zeros(size, jnp.int32),
        hs=jnp.zeros(size, bool),
        prev=jnp.full(size, leg == 1),
        last=jnp.full(size, -1.0),
        **start,
      )
      if kind == "controller" or channels:
        obs, chans = self._first_sense(channels)(dx)
        if kind == "controller":
          carry.update(obs=obs, cmd=jnp.zeros(size))
        if channels:
          carry["chans"] = chans
      # strong dtypes and the same placement before every chunk: a weak-typed start leaf, or the
      # program's own output sharding (P() on one device), would change its cache key and
      # compile the chunk a second time at the second chunk
      carry = jax.tree_util.tree_map(_strong, carry)
      params, carry = parallel.place_batch((params, carry), self.mesh, size)
      strike_times: list[list[float]] = [[] for _ in range(n)]
      for k0 in range(0, rc.steps, self.chunk):
        tic = time.perf_counter()
        carry, out = program(params, carry, k0)
        carry = parallel.place_batch(carry, self.mesh, size)
        out = {k: np.asarray(x)[:, :n] for k, x in out.items()}
        chunk_s.append(time.perf_counter() - tic)
        for k, x in out.items():
          outs.setdefault(k, []).append(x)
        for k, wk in zip(*np.nonzero(out["hs"])):
          strike_times[wk].append(float(t_axis[k0 + k]))
        if on_step is not None:
          for k in range(self.chunk):
            on_step(
              float(t_axis[k0 + k]), out["sd"][k], out["state"][k], out["ctrl"][k], out["alive"][k]
            )
        if progress is not None:
          progress(float(t_axis[k0 + self.chunk - 1]), out["alive"][-1])
        if not bool(np.any(np.asarray(carry["alive"])[:n])):
          break
      res = {k: np.asarray(carry[k])[:n] for k in ("t_alive", "dist", "effort", "strikes", "alive")}
    steps_alive = np.maximum(res["t_alive"] / rc.control_dt, 1)
    walk = lambda name: np.swapaxes(np.concatenate(outs[name]), 0, 1) if name in outs else None
    return RolloutResult(
      res["t_alive"],
      res["dist"],
      ~res["alive"],
      res["effort"] / steps_alive,
      res["strikes"].astype(np.int64),
      strike_times,
      None,
      walk("command"),
      walk("record"),
      walk("channels"),
      self.channel_names if channels else (),
      tuple(chunk_s),
    )
