"""Which multipliers a walker's robustness hinges on: a one-at-a-time screen of its falls.

`screen` walks a walker set and its one-at-a-time variants (one multiplier of one leg moved by
each delta) from the same perturbed starts (joint angles sd 0.02 rad, pelvis speed +-5 %, as the
bar's), and compares each variant's falls with the set's, start by start: the starts where one
fell and the other did not (discordant pairs) give an exact McNemar test, which is what a
paired comparison of falls on common starts needs (the starts themselves are shared, so the
variants' fall counts are not independent of the set's). A set at a local optimum of its
robustness has no variant with significantly fewer falls; a sharp one has many with more.
``experiments/tune_walker.py screen`` is its command line.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from scipy import stats as scipy_stats

from mpipjax.sim import engines
from mpipjax.sim import walker as W
from mpipjax.sim import walker_frontal as WF
from mpipjax.sim import world as world_lib
from mpipjax.sim.step import RolloutConfig
from mpipjax.tune.stages import MULTIPLIER_BOUNDS

__all__ = ["GROUPS", "holm", "mcnemar_p", "multiplier_names", "resolve_names", "screen"]

# Named groups of multipliers: the sagittal reflexes and the frontal layer (3D sets only).
GROUPS = ("all", "sagittal", "frontal")


def multiplier_names(width: int) -> tuple[str, ...]:
  """The names of a set's reflex multiplier columns: ``walker.REFLEX_NAMES`` (51), then, for a
  3D set (width 60), ``walker_frontal.FRONTAL_NAMES`` prefixed ``f_``."""
  if width == W.N_REFLEX:
    return tuple(W.REFLEX_NAMES)
  if width == W.N_REFLEX + WF.N_FRONTAL:
    return tuple(W.REFLEX_NAMES) + tuple(f"f_{n}" for n in WF.FRONTAL_NAMES)
  raise ValueError(
    f"params.reflex: expected {W.N_REFLEX} or {W.N_REFLEX + WF.N_FRONTAL} columns, got {width}"
  )


def resolve_names(names: Sequence[str], width: int) -> list[int]:
  """Column indices of ``names`` (multiplier names or one of ``GROUPS``), in the set's order."""
  all_names = multiplier_names(width)
  cols: list[int] = []
  for name in names:
    sel: Iterable[int]
    if name == "all":
      sel = range(width)
    elif name == "sagittal":
      sel = range(W.N_REFLEX)
    elif name == "frontal":
      if width == W.N_REFLEX:
        raise ValueError("names: 'frontal' needs a 3D set (a planar set has no frontal layer)")
      sel = range(W.N_REFLEX, width)
    elif name in all_names:
      sel = [all_names.index(name)]
    else:
      raise ValueError(
        f"names: unknown multiplier {name!r}; expected one of {GROUPS} or a name of {all_names}"
      )
    cols.extend(c for c in sel if c not in cols)
  if not cols:
    raise ValueError("names: expected at least one multiplier name or group")
  return sorted(cols)


def mcnemar_p(worse: int, better: int) -> float:
  """Two-sided exact McNemar p-value of ``worse`` starts where only the variant fell against
  ``better`` where only the set fell (a binomial test of the discordant pairs at 1/2; 1 for
  none)."""
  for name, v in (("worse", worse), ("better", better)):
    if isinstance(v, bool) or int(v) != v or v < 0:
      raise ValueError(f"{name}: expected a non-negative integer, got {v!r}")
  n = int(worse) + int(better)
  if n == 0:
    return 1.0
  return float(scipy_stats.binomtest(int(better), n, 0.5).pvalue)


def holm(p: Sequence[float]) -> np.ndarray:
  """Holm's (1979) step-down adjusted p-values of a family of tests (what a screen of many
  variants needs: each variant is a test)."""
  pv = np.asarray(p, np.float64)
  if pv.ndim != 1 or not np.all((pv >= 0) & (pv <= 1)):
    raise ValueError(f"p: expected a 1D array of p-values in [0, 1], got {p!r}")
  m = len(pv)
  order = np.argsort(pv, kind="stable")
  adj = np.maximum.accumulate((m - np.arange(m)) * pv[order])
  out = np.empty(m)
  out[order] = np.minimum(adj, 1.0)
  return out


def screen(
  tm: world_lib.World,
  params: W.WalkerParams,
  names: Sequence[str],
  deltas: Sequence[float],
  n: int,
  duration: float,
  seed: int,
  threads: int | None = None,
  control_dt: float = 0.01,
  legs: Sequence[str] = ("r", "l"),
  batch_walkers: int = 2048,
) -> dict:
  """The falls of a walker set and of its one-at-a-time variants on common perturbed starts.

  Args:
    tm: the world to walk (a 3D set needs the 3D world it was tuned in).
    params: one walker set (unbatched; reflex ``(2, width)``).
    names: multiplier names (`multiplier_names`) or groups (``GROUPS``).
    deltas: the steps added to each named multiplier (multiplier units; non-zero, finite).
    n: perturbed starts, the same for the set and every variant.
    duration: simulated seconds per start.
    seed: seed of the starts (``numpy.random.default_rng(seed)``, as the bar's).
    threads: MuJoCo threads (None: one per core).
    control_dt: the walker's control period (s).
    legs: the legs whose multipliers move (``"r"``, ``"l"``), one variant per leg.
    batch_walkers: walkers per engine run (bounds memory; results do not depend on it).

  Returns:
    A JSON-able dict: the set's falls and mean time alive, and per variant its leg, name, delta,
    falls, mean time alive, ``worse`` / ``better`` discordant starts, the exact McNemar p and
    its Holm adjustment over the screen's variants (``p_holm``), and whether its value is in the
    tuner's search space (``in_search_space``: ``stages.MULTIPLIER_BOUNDS``; a variant outside
    it is walked and reported all the same).
  """
  reflex = np.asarray(params.reflex, np.float64)
  init = np.asarray(params.init, np.float64)
  if reflex.ndim != 2 or reflex.shape[0] != 2 or init.shape != (W.N_INIT,):
    raise ValueError(
      f"params: expected one set (reflex (2, width), init ({W.N_INIT},)), got reflex "
      f"{reflex.shape}, init {init.shape}"
    )
  W.check_params(params)
  width = reflex.shape[1]
  cols = resolve_names(names, width)
  all_names = multiplier_names(width)
  deltas = [float(d) for d in deltas]
  if not deltas or not all(np.isfinite(d) and d != 0.0 for d in deltas):
    raise ValueError(f"deltas: expected finite non-zero steps, got {deltas!r}")
  for leg in legs:
    if leg not in W.LEGS:
      raise ValueError(f"legs: expected names among {W.LEGS}, got {leg!r}")
  if isinstance(n, bool) or int(n) != n or n < 1:
    raise ValueError(f"n: expected a positive integer, got {n!r}")
  if isinstance(batch_walkers, bool) or int(batch_walkers) != batch_walkers or batch_walkers < n:
    raise ValueError(f"batch_walkers: expected an integer >= n = {n}, got {batch_walkers!r}")
  rc = RolloutConfig(duration=duration, control_dt=control_dt)
  variants = [(leg, c, d) for leg in legs for c in cols for d in deltas]
  rows = [reflex]  # the set, then its variants
  for leg, c, d in variants:
    r = reflex.copy()
    r[W.LEGS.index(leg), c] += d
    rows.append(r)
  runner = engines.make("mujoco", tm, rc, nthread=threads)
  per = int(batch_walkers) // n  # variants per engine run (>= 1: batch_walkers >= n)
  # the same starts for every variant: they depend on the set's initial-state multipliers only,
  # which no variant moves
  starts = world_lib.initial_states(
    tm,
    W.WalkerParams(reflex.astype(np.float32), init.astype(np.float32)),
    np.random.default_rng(seed),
    n,
    joint_sd=0.02,
    speed_frac=0.05,
  )
  fell, alive = [], []
  t0 = time.time()
  for i in range(0, len(rows), per):
    chunk = rows[i : i + per]
    rp = np.repeat(np.stack(chunk), n, axis=0).astype(np.float32)
    ip = np.broadcast_to(init.astype(np.float32), (len(rp), W.N_INIT))
    st = np.tile(starts, (len(chunk), 1))
    res = runner.run(W.WalkerParams(rp, ip), st)
    fell.append(np.asarray(res.fell).reshape(len(chunk), n))
    alive.append(np.asarray(res.time_alive).reshape(len(chunk), n))
  wall = time.time() - t0
  f, a = np.concatenate(fell), np.concatenate(alive)
  base = f[0]
  out_rows: list[dict[str, Any]] = []
  for (leg, c, d), fv, av in zip(variants, f[1:], a[1:]):
    worse, better = int(np.sum(fv & ~base)), int(np.sum(base & ~fv))
    out_rows.append(
      dict(
        leg=leg,
        name=all_names[c],
        column=c,
        delta=d,
        value=float(reflex[W.LEGS.index(leg), c] + d),
        # a value the tuner cannot reach (its search space clips multipliers)
        in_search_space=bool(
          MULTIPLIER_BOUNDS[0] <= reflex[W.LEGS.index(leg), c] + d <= MULTIPLIER_BOUNDS[1]
        ),
        falls=int(fv.sum()),
        time_alive_mean=float(av.mean()),
        worse=worse,
        better=better,
        p=mcnemar_p(worse, better),
      )
    )
  for row, ph in zip(out_rows, holm([x["p"] for x in out_rows])):
    row["p_holm"] = float(ph)
  nb = int(base.sum())
  return dict(
    starts=n,
    duration=duration,
    seed=seed,
    falls=nb,
    time_alive_mean=float(a[0].mean()),
    fell=base.astype(int).tolist(),
    variants=out_rows,
    summary=dict(
      variants=len(out_rows),
      outside_search_space=sum(int(not r["in_search_space"]) for r in out_rows),
      fewer_falls=sum(int(r["falls"] < nb) for r in out_rows),
      more_falls=sum(int(r["falls"] > nb) for r in out_rows),
      # Holm-adjusted p < 0.05 over the screen's variants
      significantly_fewer=sum(
        int(r["p_holm"] < 0.05 and r["better"] > r["worse"]) for r in out_rows
      ),
      significantly_more=sum(
        int(r["p_holm"] < 0.05 and r["worse"] > r["better"]) for r in out_rows
      ),
    ),
    wall_s=round(wall, 1),
  )
