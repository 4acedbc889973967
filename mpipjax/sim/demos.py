"""Training demonstrations as the paper made them: the reflex walker on the amputee model with the
quasi-passive prosthesis plus low-frequency random offsets, segmented into strides.

The prosthesis (``prosthesis.StrideOffsetPolicy``) sets the spring offset

    theta_ref(t) = clip(A_qp c(phi(t)) + r_k, lo, hi),   r_k ~ U(-A_r, A_r) resampled per stride,

an intact-ankle-like push-off bump over the gait phase ``phi`` plus a per-stride random offset;
with ``excitation = "shape"`` it draws the bump's amplitude, timing and width and an early-stance
and a swing level per stride instead (``config.ShapeExcitation``), so that the IP's control
weights vary in shape, not only by a uniform shift (:func:`control_variance_fractions` measures
which).
Strides run from one prosthetic heel strike to the next; each becomes one demonstration (a
``(T_n, D)`` array at the control rate) with every channel of :mod:`mpipjax.sim.sensors`
(observed: foot forces, thigh angles and rates, prosthesis ankle; control: the offset; latent:
knee reaction / contact forces and moments, muscle forces and the paper's groups...).

The walker reacts to the offsets only through its sensory feedback (foot load, joint angles,
trunk pitch); :func:`offset_load_correlation` measures how much the offset moves the loads that
follow, which is what MPIP needs to learn.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

from mpipjax import data as data_lib
from mpipjax import primitives
from mpipjax.biomech import augment
from mpipjax.biomech import strides as strides_lib
from mpipjax.config import EXCITATIONS, FitConfig, ShapeExcitation, WorldConfig
from mpipjax.sim import engines
from mpipjax.sim import model as model_lib
from mpipjax.sim import prosthesis as prosthesis_lib
from mpipjax.sim import sensors as sensors_lib
from mpipjax.sim import walker as walker_lib
from mpipjax.sim import world as world_lib
from mpipjax.sim.prosthesis import StrideOffsetPolicy
from mpipjax.sim.step import RolloutConfig


@dataclasses.dataclass(frozen=True)
class SimulateConfig:
  """What ``simulate`` runs.

  params: name of a committed walker set (``mpipjax/data/walker_<name>.json``).
  walkers: parallel walkers (each from a perturbed start: joint sd 0.02 rad, speed +-5 %).
  duration: simulated seconds per walker.
  quasi_passive: amplitude A_qp of the push-off offset curve (rad).
  excitation: ``"offset"``: the quasi-passive curve plus a random offset per stride
    (``random_offset``, ``random_knots``); ``"shape"``: a random shape of the curve per stride
    (``shape``; ``random_offset`` unused).
  random_offset: half-width A_r of the per-stride random offset (rad).
  random_knots: 0: one constant random offset per stride; K >= 1: a continuous piecewise-linear
    random offset with K segments per stride (``prosthesis.StrideOffsetPolicy``), which also
    varies the offset's shape within the stride. ``excitation = "offset"`` only.
  shape: the shape excitation's ranges (``config.ShapeExcitation``).
  skip_strides: strides dropped at the start of each walker (start-up transient).
  min_stride, max_stride: strides outside this duration (s) are dropped (contact chatter, stumbles).
  seed: random seed (starts and offsets).
  threads: MuJoCo threads (None: all cores).
  world: the prosthesis (``config.WorldConfig``: spring stiffness, damping, offset bounds).
  engine: ``"mujoco"`` (plain MuJoCo threads, CPU) or ``"mjx"`` (one batched float64 MJX
    program recording every channel: thousands of walkers on a GPU; simulator knee loads only).
  chunk_seconds: simulated seconds per jitted MJX chunk.
  noise: the walkers' motor and sensory noise (``walker.WalkerNoise``; default none).
  knee_load: ``"simulator"``: the knee channels are the simulator's own knee force;
    ``"inverse_dynamics"``: estimated from the recorded GRF, COP and kinematics as a gait lab
    would (``biomech.augment``).
  out: NPZ path to write (None: don't write).
  """

  params: str = "amputee"
  walkers: int = 8
  duration: float = 30.0
  quasi_passive: float = 0.1
  random_offset: float = 0.05
  random_knots: int = 0
  excitation: str = "offset"
  shape: ShapeExcitation = ShapeExcitation()
  skip_strides: int = 2
  min_stride: float = 0.4
  max_stride: float = 2.0
  seed: int = 0
  threads: int | None = None
  world: WorldConfig = WorldConfig()
  knee_load: str = "simulator"
  engine: str = "mujoco"
  chunk_seconds: float = 2.0
  noise: walker_lib.WalkerNoise = walker_lib.WalkerNoise()
  out: str | None = None

  def __post_init__(self):
    augment.check_knee_load(self.knee_load)
    if self.engine not in ("mujoco", "mjx"):
      raise ValueError(f"engine: expected 'mujoco' or 'mjx', got {self.engine!r}")
    if self.engine == "mjx" and self.knee_load != "simulator":
      raise ValueError(
        f"knee_load: {self.knee_load!r} needs the recorded states of the MuJoCo engine; "
        "the MJX engine's demonstrations carry the simulator's knee loads"
      )
    if not self.chunk_seconds > 0:
      raise ValueError(f"chunk_seconds: must be > 0 s, got {self.chunk_seconds!r}")
    if not (isinstance(self.walkers, int) and self.walkers >= 1):
      raise ValueError(f"walkers: must be an int >= 1, got {self.walkers!r}")
    if not (self.duration > 0):
      raise ValueError(f"duration: must be > 0 s, got {self.duration!r}")
    for name in ("quasi_passive", "random_offset"):
      if not (getattr(self, name) >= 0):
        raise ValueError(f"{name}: must be >= 0 rad, got {getattr(self, name)!r}")
    if not (0 < self.min_stride < self.max_stride):
      raise ValueError(
        f"min_stride, max_stride: need 0 < min_stride < max_stride, got "
        f"{self.min_stride!r}, {self.max_stride!r}"
      )
    if not (isinstance(self.random_knots, int) and self.random_knots >= 0):
      raise ValueError(f"random_knots: must be an int >= 0, got {self.random_knots!r}")
    if self.skip_strides < 0:
      raise ValueError(f"skip_strides: must be >= 0, got {self.skip_strides!r}")
    if self.excitation not in EXCITATIONS:
      raise ValueError(
        f"excitation: expected one of {', '.join(map(repr, EXCITATIONS))}, got {self.excitation!r}"
      )
    if not isinstance(self.shape, ShapeExcitation):
      raise ValueError(f"shape: expected a config.ShapeExcitation, got {type(self.shape).__name__}")
    if self.excitation == "shape" and self.random_knots:
      raise ValueError(
        f"random_knots: {self.random_knots} is for excitation 'offset'; the shape excitation's "
        "knots are shape.knots"
      )


AMPUTEE_MODELS = ("amputee", "amputee_3d")  # walker sets' worlds the amputee pipeline walks


def model_config_for(meta: dict, world: WorldConfig = WorldConfig()) -> model_lib.ModelConfig:
  """The amputee ModelConfig of a committed walker set (its metadata say what it was tuned
  on) in `world` (whose prosthesis settings replace the tuned ones where it sets them)."""
  tuned = float(meta.get("ankle_stiffness", model_lib.ModelConfig.ankle_stiffness))
  three_d = {}
  name = str(meta.get("name", ""))
  if name.startswith("frontal:") and name != "frontal:1":  # a held stage's set
    raise ValueError(
      f"meta: the 3D set of stage {name!r} walked with its frontal plane held (hip-adduction "
      "springs, a pelvis assist); the released world needs a frontal:1 set"
    )
  if meta.get("model") == "amputee_3d":  # the world the set recorded (sets before torsional
    # friction was recorded were tuned without it)
    three_d = {k: meta.get(k, v) for k, v in model_lib.WALKING_3D.items()}
    three_d["torsional_friction"] = float(meta.get("torsional_friction", 0.0))
    # sets before the contact impedance ratio was recorded were tuned at MuJoCo's default
    three_d["impratio"] = float(meta.get("impratio", 1.0))
  return model_lib.ModelConfig(
    variant="amputee",
    visual_meshes=False,
    timestep=float(meta.get("timestep", 0.002)),
    prosthesis_side=meta.get("prosthesis_side", "r"),
    **three_d,
    **world.model_overrides(tuned),
  )


def channel_samples(
  tm: world_lib.World, states: np.ndarray, ctrls: np.ndarray, reader=None
) -> tuple[np.ndarray, tuple]:
  """All :mod:`sensors` channels for physics states (T, nstate) with ctrl (T, nu): (T, D), channels.

  ``reader``: an ``engines.ChannelReader`` of ``tm`` to reuse (its compiled program serves every
  walker of a run: chunks of 512 samples, the last one padded); it is reset first, so each
  walker's readings start from a fresh solver state as with a new reader.
  """
  reader = engines.ChannelReader(tm, dtype=None) if reader is None else reader
  reader.reset()
  return reader.all(states, ctrls, chunk=512), reader.channels


def stride_cut(config: SimulateConfig) -> strides_lib.StrideCut:
  """How the demonstrations are cut into strides (``biomech.strides``, ``"hold"`` detector).

  A prosthetic heel strike is the prosthetic foot's load rising above the walker's contact
  threshold (``walker.CONTACT_LOAD``, the load at which its reflexes switch to stance) and held
  0.1 s, at least 0.3 s after the previous one: the rule the walker's tuning measures strides
  with (``experiments/tune_walker.py``). The last 0.5 s of every walker are not searched (a
  stride there may be cut short by the end of the record or lead into a fall);
  ``skip_strides`` and ``min_stride``, ``max_stride`` select. The committed demonstrations were
  cut with exactly these settings.
  """
  return strides_lib.StrideCut(
    detector="hold",
    on=walker_lib.CONTACT_LOAD,
    hold=0.1,
    min_gap=0.3,
    skip=config.skip_strides,
    min_stride=config.min_stride,
    max_stride=config.max_stride,
    fall_margin=0.5,
    margin_always=True,
  )


def simulate(config: SimulateConfig = SimulateConfig()) -> data_lib.Demonstrations:
  """Run the training prosthesis on the amputee walker and return strides as Demonstrations.

  Raises:
    ValueError: on a bad config or if fewer than 2 clean strides came out.
  """
  if not isinstance(config, SimulateConfig):
    raise ValueError(f"config: expected a SimulateConfig, got {type(config).__name__}")
  params, meta = walker_lib.load_params(config.params)
  if meta.get("model") not in AMPUTEE_MODELS:
    raise ValueError(
      f"params: set {config.params!r} was tuned on {meta.get('model')!r}, "
      f"demonstrations need an amputee walker ({' or '.join(AMPUTEE_MODELS)})"
    )
  control_dt = float(meta.get("control_dt", 0.01))
  tm = world_lib.make_world(model_config_for(meta, config.world))
  n = config.walkers
  rng = np.random.default_rng(config.seed)
  batched = walker_lib.tile_params(params, n)
  states = world_lib.initial_states(tm, batched, rng, n, joint_sd=0.02, speed_frac=0.05)
  policy = StrideOffsetPolicy(
    quasi_passive=config.quasi_passive,
    random=config.random_offset,
    bounds=tm.model_config.offset_bounds,
    control_dt=control_dt,
    seed=config.seed + 1,
    knots=config.random_knots,
    excitation=config.excitation,
    shape=config.shape,
  )
  rc = RolloutConfig(
    duration=config.duration, control_dt=control_dt, noise=config.noise.for_population(config.seed)
  )
  show = engines.progress_printer("demonstrations", config.duration)
  trajs = []
  channels = None
  cut = stride_cut(config)
  if config.engine == "mjx":
    # One MJX program records every channel at every control step; strides are cut from the
    # prosthetic foot's normal force channels (MuJoCo: its touch sensors).
    import jax

    mjx_engine = engines.make("mjx", tm, rc, chunk_seconds=config.chunk_seconds)
    with jax.enable_x64(True):  # the MJX engine's walker runs in float64 (it falls in float32)
      res = mjx_engine.run(batched, states, prosthesis=policy, channels=True, progress=show)
    assert res.channels is not None
    triples = sensors_lib.channels(sensors_lib.sensor_layout(tm.model, tm.model_config))
    names = list(res.channel_names)
    assert names == [c[0] for c in triples]
    values = np.asarray(res.channels, np.float64)
    side = "l" if tm.model_config.prosthesis_side == "l" else "r"
    foot = (
      values[:, :, names.index(f"heel_force_{side}")]
      + values[:, :, names.index(f"toe_force_{side}")]
    )
    for w in range(n):
      start, stop = strides_lib.cut_strides(
        foot[w] / tm.sensors.total_weight,
        control_dt,
        cut,
        t_alive=res.time_alive[w],
        duration=config.duration,
      )
      for a, b in zip(start, stop):
        trajs.append(values[w, int(a) : int(b)])
    channels = triples
  else:
    runner = engines.MujocoEngine(tm, rc, nthread=config.threads)
    reader = engines.ChannelReader(tm, dtype=None, nthread=config.threads)
    res = runner.run(batched, states, prosthesis=policy, log=True, progress=show)
    assert res.log is not None  # log=True
    idx, side_i = tm.sensors, tm.spring_side
    cuts = []  # (walker, stride bounds) of the walkers with strides
    for w in range(n):
      load = (
        res.log["sensordata"][w, :, idx.heel[side_i]] + res.log["sensordata"][w, :, idx.toe[side_i]]
      ) / idx.total_weight
      start, stop = strides_lib.cut_strides(
        load, control_dt, cut, t_alive=res.time_alive[w], duration=config.duration
      )
      bounds = [(int(a), int(b)) for a, b in zip(start, stop)]
      if bounds:
        cuts.append((w, bounds))
    channels = reader.channels
    names = [c[0] for c in channels]
    # each walker's span from its first stride's start to its last's end, read from a fresh
    # solver state (channel_samples), in blocks of walkers spread over the reader's threads
    counted = engines.count_printer("channels", len(cuts))  # ~0.1 ms a sample on one core
    block = 4 * reader.nthread
    for i in range(0, len(cuts), block):
      counted(i)
      part = cuts[i : i + block]
      spans = [(bounds[0][0], bounds[-1][1] + 1) for _, bounds in part]
      read = reader.walkers(
        [res.log["state"][w, lo:hi] for (w, _), (lo, hi) in zip(part, spans)],
        [res.log["ctrl"][w, lo:hi] for (w, _), (lo, hi) in zip(part, spans)],
      )
      for (w, bounds), (lo, _), samples in zip(part, spans, read):
        samples = augment.with_knee_loads(
          config.knee_load, tm.model, tm.layout, res.log["state"][w], samples, names, control_dt, lo
        )
        for a, b in bounds:
          trajs.append(samples[a - lo : b - lo])
    counted(len(cuts))
  if len(trajs) < 2:
    raise ValueError(
      f"config: only {len(trajs)} clean strides from {n} walkers over {config.duration} s "
      f"(time alive {np.round(res.time_alive, 1).tolist()}); the walker set "
      f"{config.params!r} does not walk well enough for demonstrations"
    )
  assert channels is not None  # the engine's channels (MuJoCo: the reader's)
  schema = data_lib.Schema(tuple(data_lib.Channel(*c) for c in channels))
  demos = data_lib.Demonstrations(schema, tuple(trajs), 1.0 / control_dt)
  if config.out:
    demos.save_npz(config.out)
    with open(os.path.splitext(config.out)[0] + ".json", "w") as f:
      json.dump(
        dict(
          config=dataclasses.asdict(config),
          walker=meta.get("name", config.params),
          walker_results=meta.get("results"),
          strides=len(trajs),
          time_alive=np.round(res.time_alive, 2).tolist(),
          excitation=excitation_summary(config, tm.model_config.offset_bounds),
          control_variance=control_variance_fractions(demos),
          correlation=offset_load_correlation(demos),
        ),
        f,
        indent=1,
      )
  return demos


def offset_load_correlation(demos: data_lib.Demonstrations, side: str = "r") -> dict:
  """Across strides: Pearson correlation of the stride's mean offset with the loads in it.

  Loads: peak vertical knee reaction of each knee, peak knee contact force, and the peak of the
  summed six paper muscle groups on the prosthetic side. Returns {load name: r} and the count.
  """
  names = demos.schema.names
  other = "l" if side == "r" else "r"
  off = np.array([np.mean(a[:, names.index("prosthesis_offset")]) for a in demos.trajectories])
  loads = {
    f"knee_reaction_peak_{side}": f"knee_reaction_vertical_{side}",
    f"knee_reaction_peak_{other}": f"knee_reaction_vertical_{other}",
    f"knee_contact_peak_{side}": f"knee_contact_vertical_{side}",
    f"knee_contact_peak_{other}": f"knee_contact_vertical_{other}",
  }
  out: dict[str, int | float | None] = {"strides": int(len(off)), "offset_sd": float(np.std(off))}
  for key, ch in loads.items():
    peak = np.array([np.max(a[:, names.index(ch)]) for a in demos.trajectories])
    out[key] = float(np.corrcoef(off, peak)[0, 1]) if np.std(off) > 0 and np.std(peak) > 0 else None
  groups = [i for i, nm in enumerate(names) if nm.startswith("group_") and nm.endswith(f"_{side}")]
  if groups:
    peak = np.array([np.max(a[:, groups].sum(1)) for a in demos.trajectories])
    out[f"muscle_groups_peak_{side}"] = (
      float(np.corrcoef(off, peak)[0, 1]) if np.std(off) > 0 and np.std(peak) > 0 else None
    )
  return out


def excitation_summary(config: SimulateConfig, bounds: tuple[float, float]) -> dict:
  """What the training prosthesis varied (the demonstrations' sidecar records it).

  ``"offset"``: the per-stride offset's half-width and knots. ``"shape"``: the ranges
  (``config.ShapeExcitation``), bounds on the curve over all draws (``reach``, before the offset
  `bounds`, ``prosthesis.shape_reach``; ``may_clip``: the offset bounds lie inside them, so some
  draws may be clipped), and how far the mean curve over
  draws lies from the quasi-passive ``A_qp c(phi)`` (``mean_curve_max_deviation``, rad, over
  the phase; ``mean_curve_peak``: the mean's value at phase 0.5, ``-A_qp`` without jitter).
  """
  if config.excitation == "offset":
    return dict(mode="offset", random_offset=config.random_offset, knots=config.random_knots)
  qp, shape = config.quasi_passive, config.shape
  phi = np.linspace(0.0, 1.0, 1001)
  mean = prosthesis_lib.shape_mean_curve(phi, qp, shape)
  reach = prosthesis_lib.shape_reach(qp, shape)
  return dict(
    mode="shape",
    quasi_passive=qp,
    **dataclasses.asdict(shape),
    reach=[float(reach[0]), float(reach[1])],
    may_clip=bool(reach[0] < bounds[0] or reach[1] > bounds[1]),
    mean_curve_max_deviation=float(
      np.max(np.abs(mean - qp * prosthesis_lib.stride_offset_curve(phi)))
    ),
    mean_curve_peak=float(prosthesis_lib.shape_mean_curve(0.5, qp, shape)),
  )


def control_variance_fractions(
  source: primitives.IPModel | data_lib.Demonstrations,
  fit: FitConfig = FitConfig(),
  channels: tuple[str, ...] | None = None,
) -> dict:
  """How the control weights' variance over strides splits into principal directions.

  `source` is a fitted IP (its demonstrations' weights, ``IPModel.demo_weights``, of the
  control channels) or demonstrations (fitted here with `fit`, ``primitives.fit``: each
  stride's channels projected onto the basis; a channel's weights depend on that channel only,
  so they equal those of an IP fitted on other channels besides). `channels`: the channels
  whose weights count (default: the control group; ``prosthesis_offset`` in the walker's
  demonstrations). The fractions are of the weights (what the IP's prior and filter see), not of
  the curves over the phase.

  Returns a JSON-able dict: ``fractions``, the eigenvalues of the weights' sample covariance
  over its trace, largest first; ``uniform_shift``, the fraction of the variance along the
  weights of a constant offset (the direction the ``"offset"`` excitation excites);
  ``strides``; ``channels``.
  """
  if isinstance(source, data_lib.Demonstrations):
    model = primitives.fit(source, fit)
  elif isinstance(source, primitives.IPModel):
    model = source
  else:
    raise ValueError(f"source: expected an IPModel or Demonstrations, got {type(source).__name__}")
  layout = model.layout
  chans = layout.channels("control") if channels is None else tuple(map(layout.index, channels))
  channels = tuple(layout.names[i] for i in chans)
  idx = layout.weight_indices(chans)
  if not channels:
    raise ValueError("channels: no control channels to measure")
  w = np.asarray(model.demo_weights, np.float64)[:, idx]
  if len(w) < 2:
    raise ValueError(f"source: needs at least 2 strides, got {len(w)}")
  cov = np.atleast_2d(np.cov(w, rowvar=False))
  total = float(np.trace(cov))
  eig = np.sort(np.linalg.eigvalsh(cov))[::-1]
  # the weights of a constant 1 in every measured channel (least squares on a fine phase grid)
  phi = np.linspace(0.0, 1.0, 1001)
  feats = np.asarray(model.basis(phi), np.float64)
  const = np.linalg.lstsq(feats, np.ones_like(phi), rcond=None)[0]
  shift = np.tile(const, len(channels))
  shift /= np.linalg.norm(shift)
  return dict(
    fractions=[float(e) for e in eig / total] if total > 0 else [0.0] * len(eig),
    uniform_shift=float(shift @ cov @ shift / total) if total > 0 else 0.0,
    strides=int(len(w)),
    channels=list(channels),
  )
