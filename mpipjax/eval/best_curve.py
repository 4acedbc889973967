"""The best fixed curve: the yardstick of what a prosthesis controller could achieve here.

For a named cost (the prosthetic knee's contact impulse, the intact knee's, the six-group
prosthetic-side muscle impulse, or a 3D walker's medial knee impulse; per stride or per second) it searches the fixed offset curve over
the stride phase that minimises the cost in closed loop, by CMA-ES (evosax) over a small family
of curves, on *training* walkers (their own seed, never the evaluation's). The curve found then
walks the evaluation walkers as one more Table 1 row (``best_fixed_<cost>``), and a controller's
reduction against quasi-passive is reported as a fraction of this row's.

The family (:class:`CurveShape`, five numbers, inside the offset bounds):

    u(phi) = stance + (swing - stance) s(phi) + bump exp(-((phi - centre) / width)^2)

with ``s`` a smooth swing window (0 in stance, rising over phases 0.55-0.70, 1 in swing, back to 0
over 0.90-1.0, so the curve is continuous across heel strike). The quasi-passive curve is
``bump = -A_qp, centre = 0.5, width = 0.07, stance = swing = 0``; zero offset is ``bump = 0``.

Admissibility: a curve under which more training walkers fall than under the quasi-passive curve
(the training prosthesis's mean curve) is not admissible; its cost is replaced by a penalty above
every admissible cost. Survivors' impulses alone would be biased: larger bumps lower the loads of
the walkers that keep walking while others fall.

Search space: CMA-ES moves in R^5; :func:`decode` maps it into :data:`BOX` (``tanh`` per
coordinate, ``width`` on a log scale), so every candidate is inside the box.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from mpipjax import config as config_lib
from mpipjax import controllers as controllers_lib
from mpipjax.eval import closed_loop
from mpipjax.eval import results as results_lib
from mpipjax.sim import walker as walker_lib

CURVE_POINTS = 101
COSTS = {
  "knee": "knee_contact_vertical_r",
  "intact_knee": "knee_contact_vertical_l",
  "muscle": "muscle_impulse_r",
  # a 3D walker's medial knee impulse (prosthetic side), I[max(M_add, 0)]; NaN for a planar one
  "medial_knee": "medial_knee_impulse_r",
}
PER = ("stride", "second")
# Search box of each shape parameter (rad; phase units for centre and width).
BOX = {
  "bump": (-0.2, 0.2),
  "centre": (0.3, 0.7),
  "width": (0.03, 0.2),
  "stance": (-0.1, 0.1),
  "swing": (-0.2, 0.2),
}
SWING_WINDOW = (0.55, 0.70, 0.90, 1.0)
PENALTY = 1e3  # % added per walker fallen beyond the reference's (above any admissible cost)


class CurveShape(NamedTuple):
  """A fixed curve: bump amplitude (rad; < 0 plantarflexes), centre and width (phase), and the
  stance and swing levels (rad)."""

  bump: float
  centre: float
  width: float
  stance: float
  swing: float


def quasi_passive_shape(amplitude: float) -> CurveShape:
  """The training prosthesis's curve (``controllers.quasi_passive``) as a :class:`CurveShape`."""
  return CurveShape(-float(amplitude), 0.5, 0.07, 0.0, 0.0)


def swing_window(phi, xp=np):
  """0 in stance, 1 in swing, raised-cosine ramps over :data:`SWING_WINDOW`."""
  a, b, c, d = SWING_WINDOW
  up = 0.5 - 0.5 * xp.cos(xp.pi * xp.clip((phi - a) / (b - a), 0.0, 1.0))
  down = 0.5 + 0.5 * xp.cos(xp.pi * xp.clip((phi - c) / (d - c), 0.0, 1.0))
  return up * down


def curve(
  shape: CurveShape, bounds: tuple[float, ...] = (-np.inf, np.inf), points: int = CURVE_POINTS
) -> np.ndarray:
  """The offsets ``(points,)`` of ``shape`` at ``linspace(0, 1, points)``, clipped to ``bounds``."""
  phi = np.linspace(0.0, 1.0, points)
  s = CurveShape(*(float(v) for v in shape))
  if not (s.width > 0 and all(np.isfinite(s))):
    raise ValueError(f"shape: expected finite values and width > 0, got {s}")
  u = (
    s.stance
    + (s.swing - s.stance) * swing_window(phi)
    + s.bump * np.exp(-(((phi - s.centre) / s.width) ** 2))
  )
  lo, hi = bounds
  return np.clip(u, lo, hi)


def decode(x) -> CurveShape:
  """A search vector ``(5,)`` in R^5 as a shape inside :data:`BOX`."""
  x = np.asarray(x, np.float64)
  if x.shape != (len(BOX),) or not np.isfinite(x).all():
    raise ValueError(f"x: expected {len(BOX)} finite numbers, got shape {x.shape}")
  out = []
  for v, (name, (lo, hi)) in zip(x, BOX.items()):
    if name == "width":
      lo, hi = np.log(lo), np.log(hi)
    y = lo + (hi - lo) * 0.5 * (1.0 + np.tanh(v))
    out.append(float(np.exp(y) if name == "width" else y))
  return CurveShape(*out)


def encode(shape: CurveShape) -> np.ndarray:
  """The search vector of ``shape`` (inverse of :func:`decode`; the shape must lie strictly
  inside :data:`BOX`)."""
  out = []
  for v, (name, (lo, hi)) in zip(shape, BOX.items()):
    if name == "width":
      v, lo, hi = np.log(v), np.log(lo), np.log(hi)
    u = 2.0 * (v - lo) / (hi - lo) - 1.0
    if not -1.0 < u < 1.0:
      raise ValueError(f"shape.{name}: {v} is not strictly inside the search box {BOX[name]}")
    out.append(np.arctanh(u))
  return np.asarray(out)


# ---- CMA-ES -------------------------------------------------------------------------------------


class Search(NamedTuple):
  """What :func:`cma_search` found: the best search vector, its cost and whether it was
  admissible, and one row per generation (best so far, generation mean, sigma, seconds)."""

  x: np.ndarray
  cost: float
  admissible: bool
  history: list
  evaluations: int
  wall_s: float


def cma_search(
  objective: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
  x0,
  sigma: float = 0.5,
  population: int = 12,
  generations: int = 12,
  seed: int = 0,
  log: Callable[[str], None] | None = None,
) -> Search:
  """Minimise ``objective`` by CMA-ES (evosax), starting at ``x0``.

  ``objective(xs (P, D)) -> (cost (P,), admissible (P,) bool)`` scores a whole generation at
  once (one batched closed-loop run). The start is scored first, so the result is never worse
  than the start; the best admissible candidate seen is returned (the best inadmissible one only
  if none was admissible).
  """
  import jax

  from mpipjax.tune.cmaes import cma_es_class

  x0 = np.asarray(x0, np.float64)
  if x0.ndim != 1 or not np.isfinite(x0).all():
    raise ValueError(f"x0: expected a finite 1-D search vector, got shape {x0.shape}")
  for name, v in (("population", population), ("generations", generations)):
    if not (isinstance(v, (int, np.integer)) and v >= (2 if name == "population" else 1)):
      raise ValueError(f"{name}: expected an int >= {2 if name == 'population' else 1}, got {v!r}")
  if not (np.isfinite(sigma) and sigma > 0):
    raise ValueError(f"sigma: expected > 0, got {sigma!r}")
  t0 = time.perf_counter()
  es = cma_es_class()(population_size=population, solution=jnp.zeros(x0.shape[0]))
  params = es.default_params.replace(std_init=sigma)
  ask, tell = jax.jit(es.ask), jax.jit(es.tell)
  state = es.init(jax.random.key(seed), jnp.asarray(x0, jnp.float32), params)
  cost, ok = objective(x0[None])
  best = (not bool(ok[0]), float(cost[0]), x0)
  history = [dict(generation=0, best=best[1], mean=best[1], sigma=sigma, wall_s=0.0)]
  evaluations = 1
  for g in range(1, generations + 1):
    key = jax.random.key(seed * 1_000_003 + g)
    xs, state = ask(key, state, params)
    xs64 = np.asarray(xs, np.float64)
    cost, ok = objective(xs64)
    cost, ok = np.asarray(cost, np.float64), np.asarray(ok, bool)
    evaluations += len(xs64)
    for j in range(len(xs64)):
      cand = (not bool(ok[j]), float(cost[j]), xs64[j])
      if cand[:2] < best[:2]:
        best = cand
    state, _ = tell(key, xs, jnp.asarray(cost, jnp.float32), state, params)
    row = dict(
      generation=g,
      best=best[1],
      mean=float(np.mean(cost)),
      sigma=float(np.asarray(state.std)),
      admissible=int(ok.sum()),
      wall_s=time.perf_counter() - t0,
    )
    history.append(row)
    if log:
      log(
        f"  gen {g}: best {row['best']:.3f}, mean {row['mean']:.3f}, "
        f"{row['admissible']}/{len(xs64)} admissible, sigma {row['sigma']:.3f}"
      )
  return Search(best[2], best[1], not best[0], history, evaluations, time.perf_counter() - t0)


# ---- closed-loop measures -----------------------------------------------------------------------


def walker_measures(run: closed_loop.ClosedLoopRun, knee: str = COSTS["knee"]) -> dict:
  """Each walker's mean over its counted strides, per stride and per second, of every cost in
  :data:`COSTS`: ``{cost: {"stride": (n,), "second": (n,)}}`` (NaN for a walker without a
  counted stride), plus ``"strides"`` (n,) counts. Per second: the sum of the walker's counted
  strides' impulses over the sum of their durations."""
  m, names, values = results_lib.run_metrics(run)
  valid = np.asarray(m.valid, bool)
  time_s = np.where(valid, np.asarray(m.stride_time), 0.0)
  per_stride = {
    "knee": results_lib.stride_integral(values, names, knee, run.strides, run.dt),
    "intact_knee": results_lib.stride_integral(
      values, names, COSTS["intact_knee"], run.strides, run.dt
    ),
    "muscle": np.asarray(m.muscle_impulse_r),
    "medial_knee": (
      np.full(valid.shape, np.nan)
      if m.medial_knee_impulse_r is None
      else np.asarray(m.medial_knee_impulse_r)
    ),
  }
  count = valid.sum(1)
  out: dict = {"strides": count}
  with np.errstate(invalid="ignore", divide="ignore"):
    for name, v in per_stride.items():
      total = np.where(valid, v, 0.0).sum(1)
      out[name] = {
        "stride": np.where(count > 0, total / np.maximum(count, 1), np.nan),
        "second": np.where(count > 0, total / np.where(count > 0, time_s.sum(1), 1.0), np.nan),
      }
  return out


class TrainingWalkers:
  """The training walkers of ``cfg.yardstick`` (its seed, walkers, duration and engine; the
  world, walker and prosthesis tick of ``cfg``), walking fixed curves: :meth:`measure`.

  One object serves every search and identification of a run: the engine's programs are
  compiled once, and a set of curves measured before (the quasi-passive reference of each
  search) is not walked again (a walk is deterministic: the same curves give the same numbers).
  """

  def __init__(self, cfg: config_lib.Config):
    ys = cfg.yardstick
    self.cfg = cfg
    self.cl = dataclasses.replace(
      closed_loop.config_for(cfg),
      walkers=ys.walkers,
      duration=ys.duration,
      seed=ys.seed,
      engine=ys.engine,
    )
    self.walkers = closed_loop.make_walkers(self.cl)
    self.bounds = tuple(self.walkers.tm.model_config.offset_bounds)
    self.knee = results_lib.knee_channel(cfg)
    self.controller = make_controller(cfg, self.walkers, curve(quasi_passive_shape(0.0)))
    self.tiled: dict[int, closed_loop.Walkers] = {}
    self.walked = 0  # curves walked so far
    self._measured: dict[tuple, dict] = {}  # measure's results by the curves' bytes

  def measure(self, curves: np.ndarray, reuse: bool = True) -> dict:
    """Walk ``curves`` (P, G), each on a copy of the walkers, in one run: ``{cost: {per:
    (P, n)}}`` walker measures (:func:`walker_measures`), ``"fell"`` and ``"strides"`` (P, n).
    The same ``curves`` measured again return the first walk's numbers (copies) unwalked, unless
    ``reuse`` is False (e.g. to time a walk)."""
    curves = np.asarray(curves, np.float64)
    key = (curves.shape, curves.tobytes())
    if not reuse or key not in self._measured:
      self._measured[key] = self._walk(curves)
    return _copy_measures(self._measured[key])

  def _walk(self, curves: np.ndarray) -> dict:
    p, n = len(curves), len(self.walkers.states)
    if p not in self.tiled:
      self.tiled[p] = closed_loop.tile_walkers(self.walkers, p) if p > 1 else self.walkers
    run = closed_loop.run(
      "training_walkers",
      self.controller,
      self.tiled[p],
      self.cl,
      progress=False,
      curves=np.repeat(curves, n, axis=0),
    )
    m = walker_measures(run, self.knee)
    out: dict = {c: {k: m[c][k].reshape(p, n) for k in PER} for c in COSTS}
    out["fell"] = np.asarray(run.fell, bool).reshape(p, n)
    out["strides"] = m["strides"].reshape(p, n)
    self.walked += p
    return out


def _copy_measures(m: dict) -> dict:
  return {k: _copy_measures(v) if isinstance(v, dict) else np.array(v) for k, v in m.items()}


def require_3d_walker(cfg: config_lib.Config, what: str) -> None:
  """Raise ``ValueError`` (``what`` + why) unless ``cfg.walker.params`` is a 3D walker set: the
  medial knee impulse needs the frontal-plane knee moment."""
  model = walker_lib.load_params(cfg.walker.params)[1].get("model")
  if model != "amputee_3d":
    raise ValueError(
      f"{what} a 3D walker (the medial knee impulse); walker.params {cfg.walker.params!r} was "
      f"tuned on {model!r}"
    )


class Objective:
  """The closed-loop objective of a curve search on the training walkers.

  ``self(xs (P, 5))`` walks the P decoded curves on ``P`` copies of the walkers in one run and
  returns ``(cost (P,), admissible (P,))``: cost = 100 (mean over walkers of the per-walker mean
  measure / the quasi-passive curve's - 1) %, plus :data:`PENALTY` per walker fallen beyond the
  quasi-passive curve's falls on the same walkers.
  """

  def __init__(self, cfg: config_lib.Config, cost: str, per: str = "stride", walkers=None):
    if cost not in COSTS:
      raise ValueError(f"cost: expected one of {list(COSTS)}, got {cost!r}")
    if per not in PER:
      raise ValueError(f"per: expected one of {PER}, got {per!r}")
    self.cost, self.per = cost, per
    if cost == "medial_knee":  # before anything walks
      require_3d_walker(cfg, "cost: 'medial_knee' needs")
    if walkers is not None and walkers.cfg != cfg:
      raise ValueError("walkers: a TrainingWalkers of another config than cfg's")
    self.training = TrainingWalkers(cfg) if walkers is None else walkers
    self.bounds = self.training.bounds
    qp = self.training.measure(
      curve(quasi_passive_shape(cfg.demos.quasi_passive), self.bounds)[None]
    )
    self.reference_falls = int(qp["fell"][0].sum())
    if np.all(np.isnan(qp[cost][per][0])):
      raise ValueError(
        f"cost: no training walker has a counted stride of {cost!r} under the quasi-passive "
        f"curve ([yardstick] walkers {cfg.yardstick.walkers}, duration {cfg.yardstick.duration} s)"
      )
    self.reference = float(np.nanmean(qp[cost][per][0]))

  def __call__(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    curves = np.stack([curve(decode(x), self.bounds) for x in xs])
    m = self.training.measure(curves)
    mean = np.nanmean(np.where(m["strides"] > 0, m[self.cost][self.per], np.nan), axis=1)
    pct = 100.0 * (mean / self.reference - 1.0)
    extra = m["fell"].sum(1) - self.reference_falls
    admissible = (extra <= 0) & np.isfinite(pct)
    cost = np.where(admissible, pct, PENALTY * np.maximum(extra, 1) + np.nan_to_num(pct, nan=0.0))
    return cost, admissible


def make_controller(cfg: config_lib.Config, walkers: closed_loop.Walkers, offsets: np.ndarray):
  """A ``fixed_curve`` controller of ``offsets`` on the sensors' channels (the passive and FSM
  controllers' channels), clipped to the world's offset bounds."""
  layout = closed_loop.sensor_layout(1.0 / walkers.control_dt)
  lo, hi = walkers.tm.model_config.offset_bounds
  ccfg = controllers_lib.ControllerConfig(
    control=("prosthesis_offset",),
    control_rate=1.0 / (walkers.control_dt * cfg.eval.prosthesis_every),
    command_lo=(lo,),
    command_hi=(hi,),
  )
  clock = controllers_lib.QuasiPassiveConfig(load_channels=("heel_force_r", "toe_force_r"))
  return controllers_lib.fixed_curve(
    layout, offsets, clock, float(walkers.tm.sensors.total_weight), ccfg
  )


def search(
  cfg: config_lib.Config,
  cost: str,
  per: str | None = None,
  log=None,
  walkers: TrainingWalkers | None = None,
) -> dict:
  """The best fixed curve for ``cost`` on ``cfg.yardstick``'s training walkers (``walkers``: a
  :class:`TrainingWalkers` of ``cfg`` to reuse, e.g. across the costs of one run): a JSON-able
  dict with the shape, the tabulated curve, the training cost (% vs quasi-passive), falls,
  the search history and its speed."""
  ys = cfg.yardstick
  per = ys.per if per is None else per
  say = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
  t0 = time.perf_counter()
  obj = Objective(cfg, cost, per, walkers)
  say(
    f"best fixed curve ({cost}, per {per}): {ys.walkers} training walkers x {ys.duration:.0f} s, "
    f"population {ys.population}, {ys.generations} generations"
  )
  x0 = encode(quasi_passive_shape(0.0)._replace(bump=1e-3))
  res = cma_search(obj, x0, ys.sigma, ys.population, ys.generations, ys.seed, log=say)
  shape = decode(res.x)
  return dict(
    cost=cost,
    per=per,
    shape=shape._asdict(),
    curve=curve(shape, obj.bounds).tolist(),
    training_percent=res.cost,
    admissible=res.admissible,
    reference=obj.reference,
    reference_falls=obj.reference_falls,
    history=res.history,
    evaluations=res.evaluations,
    walker_seconds=res.evaluations * ys.walkers * ys.duration,
    wall_s=time.perf_counter() - t0,
    settings=dataclasses.asdict(ys),
  )


def save(path: str, result: dict) -> None:
  os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
  with open(path, "w") as f:
    json.dump(result, f, indent=1, default=float)


def load(path: str) -> dict:
  """A search result written by :func:`save`, checked (no pickles: JSON)."""
  with open(path) as f:
    out = json.load(f)
  for key in ("cost", "per", "shape", "curve"):
    if key not in out:
      raise ValueError(f"{path}: not a best-curve result (no {key!r})")
  c = np.asarray(out["curve"], np.float64)
  if c.ndim != 1 or len(c) < 2 or not np.isfinite(c).all():
    raise ValueError(f"{path}: curve must be a finite list of >= 2 offsets")
  return out
