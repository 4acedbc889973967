"""The staged CMA-ES walker tuner (evosax), resumable through orbax checkpoints.

`run` tunes the walker through ``TuneConfig.stages`` in order, each stage's CMA-ES starting at
the last stage's best walker; `run_stage` is one stage:

* the start is scored once, so that a stage never returns something worse;
* each generation asks CMA-ES for ``population`` candidates, scores them
  (`mpipjax.tune.evaluate.evaluate`), tells CMA-ES their costs and keeps the best candidate
  seen (under `rank`);
* the stage ends when its best candidate's rollouts all pass (alive for the whole duration at
  a speed >= v_lo - 0.1) after at least ``min_generations``, after ``max_generations``, or when
  the run's ``time_budget`` is spent;
* at its end the best sample (scored on one draw of starts) and the CMA-ES mean are re-scored
  on ``final_rollouts`` fresh starts and the better one is kept (the mean is often the more
  robust walker).

Files under ``out_dir``: ``walker_<stage>.json`` (the stage's best walker with its
provenance), ``progress.tsv`` (a row per generation), ``summary.json`` (a line per run),
``resume.json`` and ``ckpt/`` (the CMA-ES state every ``checkpoint_every`` generations). A rerun
with the same ``out_dir`` resumes: in the interrupted stage at the generation after the last
checkpoint; after a stage that ended, at the next stage (or the same one, restarted from its
best, where it did not reach its bar).

Seeds: CMA-ES of stage ``si`` starts from ``key(seed + si)``; generation ``g`` asks and tells
with ``key(seed * 1_000_003 + 7919 si + g)`` and draws its starts from ``10_000 si + g`` (the
re-score from ``10_000 si + 9_999``).
"""

from __future__ import annotations

import functools
import json
import os
import shlex
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mpipjax.sim import model as M
from mpipjax.sim import walker as W
from mpipjax.tune import stages as stages_lib
from mpipjax.tune.config import TuneConfig
from mpipjax.tune.evaluate import evaluate

PROGRESS_COLUMNS = (
  "stage",
  "gen",
  "best_cost",
  "mean_cost",
  "ok_frac_best",
  "speed_best",
  "sigma",
  "evals_per_s",
  "steps_per_s",
  "wall",
  "knee_load_r_best",
  "knee_load_l_best",
  "asym_best",
)

_say = functools.partial(print, flush=True)


def cma_es_class():
  """evosax's CMA-ES class (an ImportError naming the extra where evosax is missing)."""
  try:
    from evosax.algorithms import CMA_ES
  except ImportError as e:
    raise ImportError("CMA-ES needs evosax, a dependency of mpipjax: pip install evosax") from e
  return CMA_ES


def rank(cost: float | np.ndarray, ok, keep_ok: bool) -> tuple[int, float]:
  """Sort key of a candidate: with ``keep_ok``, candidates whose rollouts all pass come first."""
  return (0 if (not keep_ok or bool(np.all(ok))) else 1, float(cost))


def pick(cost: np.ndarray, ok: np.ndarray, keep_ok: bool) -> int:
  """Index of the best candidate of (P,) costs with (P, K) rollout passes under `rank`."""
  return min(range(len(cost)), key=lambda i: rank(cost[i], ok[i], keep_ok))


def _row(info: dict, j: int) -> dict:
  """Candidate ``j``'s entries of an `evaluate` info dict."""
  return {k: (v[j] if np.ndim(v) else v) for k, v in info.items()}


def command_line() -> str:
  """This process' command line, shell-quoted (the provenance's ``command``)."""
  return " ".join(shlex.quote(a) for a in sys.argv)


def provenance(cfg: TuneConfig, stage_name: str, command: str, extra: dict) -> dict:
  """Metadata saved with a stage's walker (``walker.save_params``)."""
  return dict(
    name=stage_name,
    command=command,
    seed=cfg.seed,
    mujoco=mujoco.__version__,
    jax=jax.__version__,
    timestep=cfg.timestep,
    control_dt=cfg.control_dt,
    delayed=False,
    ankle_stiffness=cfg.stiffness,
    torque_limit=cfg.torque_limit,
    offset_bounds=list(cfg.offset_bounds),
    training_prosthesis=dict(
      quasi_passive=cfg.qp_amplitude,
      excitation=cfg.excitation,
      random_offset=cfg.random_offset,
      shape_amplitude=cfg.shape_amplitude,
    ),
    model=stages_lib.model_variant(stage_name),
    prosthesis_side="r",
    # a 3D set's world (demos.model_config_for rebuilds it from these)
    **(
      dict(M.WALKING_3D, impratio=cfg.impratio)
      if stages_lib.model_variant(stage_name).endswith("_3d")
      else {}
    ),
    **extra,
  )


def _write_resume(out_dir: str, stage: int, generation: int, best: W.WalkerParams, **extra):
  with open(os.path.join(out_dir, "resume.json"), "w") as f:
    json.dump(
      dict(
        stage=stage,
        generation=generation,
        best_reflex=np.asarray(best.reflex).tolist(),
        best_init=np.asarray(best.init).tolist(),
        **extra,
      ),
      f,
    )


class StageResult(NamedTuple):
  """What `run_stage` returns.

  Attributes:
    best: the stage's best walker.
    record: the stage's summary (cost, generations, whether it reached its bar, gait numbers).
    first_generation: the stage's first generation index (> 0 where it resumed).
    generation: the generation index the stage stopped at (its last generation + 1).
    start_cost: the cost of the start ``x0``.
    state: the final CMA-ES state.
  """

  best: W.WalkerParams
  record: dict
  first_generation: int
  generation: int
  start_cost: float
  state: Any


def run_stage(
  stage: stages_lib.Stage,
  si: int,
  x0: np.ndarray,
  cfg: TuneConfig,
  checkpoints,
  *,
  resume: dict | None = None,
  step_offset: int = 0,
  t_start: float | None = None,
  progress=None,
  say: Callable[[str], None] = _say,
  on_generation: Callable[[dict], None] | None = None,
) -> StageResult:
  """CMA-ES over one stage, from the search vector ``x0``.

  Args:
    stage: the built stage (`stages.make_stage`).
    si: the stage's index in ``cfg.stages`` (seeds, checkpoints).
    x0: (D,) start search vector (`stages.encode` of the last stage's best).
    cfg: the tuner's settings.
    checkpoints: an ``orbax.checkpoint.CheckpointManager``; the CMA-ES state is saved every
      ``cfg.checkpoint_every`` generations at step ``step_offset + g``, with ``resume.json``
      under ``cfg.out_dir``.
    resume: a ``resume.json`` dict of this stage with ``generation >= 0``: continue from its
      checkpoint at the generation after it.
    step_offset: checkpoint step of the stage's generation 0.
    t_start: the run's start (``time.time()``) for ``cfg.time_budget``; None: now.
    progress: a text file that gets a `PROGRESS_COLUMNS` row per generation, or None.
    say: where progress lines go.
    on_generation: called after each generation with a dict of its numbers (``stage``,
      ``generation``, ``best_cost``, ``generation_min``, ``mean_cost``, ``sigma``,
      ``best_ok_fraction``) after its checkpoint is written.
  """
  import orbax.checkpoint as ocp

  t_start = time.time() if t_start is None else t_start
  name = stage.name
  es = cma_es_class()(population_size=cfg.population, solution=jnp.zeros(x0.shape[0]))
  es_params = es.default_params.replace(std_init=cfg.sigma)
  ask, tell = jax.jit(es.ask), jax.jit(es.tell)
  state = es.init(jax.random.key(cfg.seed + si), jnp.asarray(x0), es_params)
  gen0 = 0
  if resume is not None and resume["generation"] >= 0:
    step = resume.get("checkpoint_step", checkpoints.latest_step())
    if step is not None:
      state = checkpoints.restore(step, args=ocp.args.StandardRestore(state))
      gen0 = resume["generation"] + 1
  # Score the starting point once so a stage never returns something worse.
  c0, i0 = evaluate(stage, x0[None], cfg, gen_seed=10_000 * si)
  best_x, best_c, best_info = x0, float(c0[0]), _row(i0, 0)
  say(
    f"[{name}] start cost {best_c:.2f} alive {best_info['alive']} speed "
    f"{np.round(best_info['speed'], 2)} knee load "
    f"{np.round(np.mean(best_info['knee_load'], 0), 2)} BW foot load "
    f"{np.round(np.mean(best_info['grf'], 0), 2)} BW asym "
    f"{float(np.mean(best_info['asym'])):.2f} stride sd "
    f"{np.round(np.mean(best_info['stride_sd'], 0), 3)} s"
  )
  start_cost = best_c
  t_stage = time.time()
  done = bool(np.all(best_info["ok"])) and cfg.min_generations <= 0
  g = gen0
  gens_run = 0
  while not done and g < cfg.max_generations:
    if time.time() - t_start > cfg.time_budget:
      break
    t0 = time.time()
    key = jax.random.key(cfg.seed * 1_000_003 + 7919 * si + g)
    xs, state = ask(key, state, es_params)
    xs_np = np.asarray(xs)
    cost, info = evaluate(stage, xs_np, cfg, gen_seed=10_000 * si + g)
    state, _ = tell(key, xs, jnp.asarray(cost, jnp.float32), state, es_params)
    j = int(np.argmin(cost))
    jb = pick(cost, info["ok"], cfg.keep_ok)
    if rank(cost[jb], info["ok"][jb], cfg.keep_ok) < rank(best_c, best_info["ok"], cfg.keep_ok):
      best_c, best_x = float(cost[jb]), xs_np[jb]
      best_info = _row(info, jb)
    dt = time.time() - t0
    evals = xs_np.shape[0] * cfg.rollouts
    sigma = float(state.std)
    kl = np.mean(best_info["knee_load"], 0)
    if progress is not None:
      progress.write(
        f"{name}\t{g}\t{best_c:.3f}\t{float(np.mean(cost)):.3f}\t"
        f"{float(np.mean(best_info['ok'])):.2f}\t{float(np.mean(best_info['speed'])):.3f}\t"
        f"{sigma:.4f}\t{evals / dt:.1f}\t{info['steps'] / dt:.0f}\t{time.time() - t_start:.1f}\t"
        f"{kl[0]:.2f}\t{kl[1]:.2f}\t{float(np.mean(best_info['asym'])):.3f}\n"
      )
      progress.flush()
    say(
      f"[{name}] gen {g} best {best_c:.2f} (gen min {cost[j]:.2f}, mean {np.mean(cost):.1f}) "
      f"ok {np.sum(best_info['ok'])}/{cfg.rollouts} speed {np.round(best_info['speed'], 2)} "
      f"alive {np.round(best_info['alive'], 1)} knee load {np.round(kl, 2)} BW asym "
      f"{float(np.mean(best_info['asym'])):.2f} stride sd "
      f"{np.round(np.mean(best_info['stride_sd'], 0), 3)} sigma {sigma:.3f} "
      f"{evals / dt:.1f} evals/s "
      f"{info['steps'] / dt / 1e3:.0f}k steps/s"
    )
    gens_run += 1
    if (g + 1) % cfg.checkpoint_every == 0:
      checkpoints.save(step_offset + g, args=ocp.args.StandardSave(state))
      checkpoints.wait_until_finished()
      _write_resume(
        cfg.out_dir,
        si,
        g,
        stages_lib.decode(best_x, stage.symmetric, stage.width),
        checkpoint_step=step_offset + g,
        step_offset=step_offset,
      )
    if on_generation is not None:
      on_generation(
        dict(
          stage=name,
          generation=g,
          best_cost=best_c,
          generation_min=float(cost[j]),
          mean_cost=float(np.mean(cost)),
          sigma=sigma,
          best_ok_fraction=float(np.mean(best_info["ok"])),
        )
      )
    g += 1
    done = bool(np.all(best_info["ok"])) and gens_run >= cfg.min_generations
  reached = bool(np.all(best_info["ok"]))
  rescore = None
  if gens_run > 0 and cfg.final_rollouts > 0:
    # The best sample was scored on one draw of starts; re-score it and the CMA-ES mean on
    # fresh starts and keep the better (the mean is often the more robust walker).
    cand = np.stack([best_x, np.asarray(state.mean)])
    cf, inf = evaluate(stage, cand, cfg, gen_seed=10_000 * si + 9_999, rollouts=cfg.final_rollouts)
    j = pick(cf, inf["ok"], cfg.keep_ok)
    say(
      f"[{name}] final re-score on {cfg.final_rollouts} fresh starts: best sample {cf[0]:.2f} "
      f"(ok {int(inf['ok'][0].sum())}), CMA mean {cf[1]:.2f} (ok {int(inf['ok'][1].sum())}); "
      f"keeping the {'mean' if j else 'best sample'}"
    )
    best_x, best_c = cand[j], float(cf[j])
    best_info = _row(inf, j)
    rescore = dict(
      kept="mean" if j else "best_sample",
      ok_fraction=float(np.mean(best_info["ok"])),
      rollouts=cfg.final_rollouts,
    )
  best = stages_lib.decode(best_x, stage.symmetric, stage.width)
  c = cfg.cost
  record = dict(
    stage=name,
    generations=gens_run,
    best_cost=best_c,
    reached=reached,
    rescore=rescore,
    speed=np.asarray(best_info["speed"]).round(3).tolist(),
    alive=np.asarray(best_info["alive"]).round(2).tolist(),
    knee_load_bw=np.mean(best_info["knee_load"], 0).round(2).tolist(),
    foot_load_bw=np.mean(best_info["grf"], 0).round(2).tolist(),
    step_asymmetry=round(float(np.mean(best_info["asym"])), 3),
    stride_sd_s=np.mean(best_info["stride_sd"], 0).round(4).tolist(),
    wall_s=round(time.time() - t_stage, 1),
    popsize=cfg.population,
    rollouts=cfg.rollouts,
    duration=cfg.duration,
    engine=cfg.engine,
    backend=jax.default_backend(),
    evaluations=gens_run * cfg.population * cfg.rollouts,
    load_cost=dict(
      knee_weight=c.weights.knee_load,
      knee_target=c.knee_target,
      grf_weight=c.weights.grf,
      grf_target=c.grf_target,
      percentile=c.load_percentile,
      asym_weight=c.weights.asymmetry,
      asym_target=c.asym_target,
      stride_sd_weight=c.weights.stride_sd,
      stride_sd_target=c.stride_sd_target,
    ),
  )
  return StageResult(best, record, gen0, g, start_cost, state)


def run(
  cfg: TuneConfig,
  *,
  command: str | None = None,
  say: Callable[[str], None] = _say,
  on_generation: Callable[[dict], None] | None = None,
  make_stage: Callable[[str, TuneConfig], stages_lib.Stage] = stages_lib.make_stage,
) -> list[dict]:
  """Tune the walker through ``cfg.stages`` (resuming from ``cfg.out_dir`` where it holds a run).

  The rollouts run on JAX's default device; with ``engine="mujoco"`` pin JAX to the CPU first
  (``jax.config.update("jax_platforms", "cpu")``, as ``experiments/tune_walker.py`` does) so that
  the walker's per-control-step update does not go to an accelerator.

  Args:
    cfg: the settings; ``cfg.start`` and ``cfg.out_dir`` must be set.
    command: the provenance's command line; None is this process' (`command_line`).
    say: where progress lines go.
    on_generation: see `run_stage`.
    make_stage: builds a stage from its name and ``cfg`` (`stages.make_stage`; a caller that
      runs several times over the same stages may hand out built ones, whose rollout programs
      are compiled already).

  Returns:
    The record of each stage run (`StageResult.record`); the run stops after a stage that did
    not reach its bar, or once ``cfg.time_budget`` is spent.
  """
  if not cfg.start:
    raise ValueError("tune.start: expected the path of a start set (.json or MyoAssist .txt)")
  if not cfg.out_dir:
    raise ValueError("tune.out_dir: expected a results directory")
  import orbax.checkpoint as ocp

  cma_es_class()  # fail before any rollout where evosax is missing
  command = command_line() if command is None else command
  out = cfg.out_dir
  os.makedirs(out, exist_ok=True)
  t_start = time.time()
  best = stages_lib.scale_start(stages_lib.load_start(cfg.start), cfg.start_scale)
  ckpt_dir = os.path.abspath(os.path.join(out, "ckpt"))
  mgr = ocp.CheckpointManager(ckpt_dir, options=ocp.CheckpointManagerOptions(max_to_keep=2))
  resume = None
  step_offset = 0
  meta_path = os.path.join(out, "resume.json")
  if os.path.exists(meta_path):
    with open(meta_path) as f:
      resume = json.load(f)
    best = W.WalkerParams(
      np.asarray(resume["best_reflex"], np.float32), np.asarray(resume["best_init"], np.float32)
    )
    step_offset = resume.get("step_offset", 0)
    say(f"resuming at stage {resume['stage']} generation {resume['generation']}")
  summary = []
  with open(os.path.join(out, "progress.tsv"), "a") as log:
    log.write("\t".join(PROGRESS_COLUMNS) + "\n")
    for si, name in enumerate(cfg.stages):
      if resume is not None and si < resume["stage"]:
        continue
      stage = make_stage(name, cfg)
      res = run_stage(
        stage,
        si,
        stages_lib.encode(stages_lib.with_width(best, stage.width), stage.symmetric),
        cfg,
        mgr,
        resume=resume if resume is not None and si == resume["stage"] else None,
        step_offset=step_offset,
        t_start=t_start,
        progress=log,
        say=say,
        on_generation=on_generation,
      )
      resume = None
      step_offset += res.generation
      best, rec = res.best, res.record
      summary.append(rec)
      say(f"[{name}] done: {json.dumps(rec)}")
      W.save_params(
        os.path.join(out, f"walker_{name.replace(':', '_')}.json"),
        best,
        **provenance(cfg, name, command, dict(tuning=rec)),
      )
      # An unfinished stage restarts (CMA-ES from its best) on resume; a finished one is skipped.
      _write_resume(out, si + 1 if rec["reached"] else si, -1, best, step_offset=step_offset)
      if not rec["reached"]:
        say(f"[{name}] did not reach its bar; stopping here")
        break
      if time.time() - t_start > cfg.time_budget:
        say("time budget spent")
        break
  with open(os.path.join(out, "summary.json"), "a") as f:
    f.write(json.dumps(summary) + "\n")
  say("summary " + json.dumps(summary))
  return summary
