"""The paper's simulation experiment (Table 1, Figs. 4-5) on the simulated transtibial amputee.

1. Demonstrations: the reflex walker on the amputee model with the quasi-passive prosthesis plus
   low-frequency random offsets, strides segmented at prosthetic heel strike
   (:func:`mpipjax.sim.demos.simulate`).
2. Fit the IP on the configured channels (observed sensors, latent knee forces and the summed
   prosthetic-side muscle groups, the control).
3. Evaluate passive, reactive IP, MPIP knee-force reduction, MPIP muscle-force reduction and the
   impedance FSM on the same walkers (same perturbed starts) in closed loop
   (:mod:`mpipjax.eval.closed_loop`).
4. Per-stride metrics, mean ± sd, paired differences against passive with 95% CIs, local dynamic
   stability, forecast quality of the latent channels, figures; CSV + Markdown + JSON under
   ``out_dir/name`` (``runs/`` by default; the committed reference results in
   ``experiments/results/<name>/`` are compared with, never written, unless ``out_dir`` names
   them), and a few closing lines: the headline numbers and their comparison with the reference
   (:mod:`mpipjax.eval.headline`).

Knee force: the cost and the main "vertical knee impulse" use the channel named in
``mpc.knee_channel`` (default ``knee_contact_vertical_r``: the bone-on-bone estimate, reaction
plus the muscles crossing the knee, which is the paper's "sum of all external forces ...
including ... muscle forces"); the metrics module's vertical knee impulse integrates the
intersegmental reaction (``knee_reaction_vertical_*``); both are reported.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from collections.abc import Sequence

import numpy as np

from mpipjax import config as config_lib
from mpipjax import controllers, demonstrations
from mpipjax import data as data_lib
from mpipjax.biomech import stability
from mpipjax.costs import (
  ANKLE_SYMMETRY,
  CONTROL_CHANGE,
  CONTROL_MAHALANOBIS,
  KNEE_FORCE_INCREASE,
  KNEE_FORCE_REDUCTION,
  MUSCLE_FORCE_REDUCTION,
)
from mpipjax.data import Demonstrations
from mpipjax.eval import best_curve, calibration, closed_loop, identification, report, store
from mpipjax.eval import headline as headline_lib
from mpipjax.eval import results as results_lib
from mpipjax.primitives import IPModel, fit, reconstruction_report

PROSTHETIC_MUSCLES = "muscle_groups_r"
DEFAULT_CHANNELS = (
  "heel_force_r",
  "toe_force_r",
  "heel_force_l",
  "toe_force_l",
  "thigh_angle_r",
  "thigh_angle_l",
  "thigh_velocity_r",
  "thigh_velocity_l",
  "prosthesis_ankle_angle",
  "prosthesis_ankle_velocity",
  "knee_contact_vertical_r",
  "knee_contact_vertical_l",
  PROSTHETIC_MUSCLES,
  "ankle_angle_l",
  "prosthesis_offset",
)
CONTROLLERS = config_lib.CONTROLLERS
MEDIAL_KNEE_CHANNEL = "knee_adduction_moment_r"
# The MPIP rows: the cost term at weight 1 and the knee channel it acts on (None: the config's
# ``mpc.cost.knee_channels[0]``).
MPIP_ROWS = {
  "mpip_knee": (KNEE_FORCE_REDUCTION, None),
  "mpip_muscle": (MUSCLE_FORCE_REDUCTION, None),
  "mpip_intact_knee": (KNEE_FORCE_REDUCTION, "knee_contact_vertical_l"),
  # a 3D walker's: the squared external knee adduction moment of the prosthetic side's knee
  # (the quadratic the MPC solves; the table's measure is its medial impulse, I[max(M, 0)])
  "mpip_medial_knee": (KNEE_FORCE_REDUCTION, MEDIAL_KNEE_CHANNEL),
  "mpip_knee_increase": (KNEE_FORCE_INCREASE, None),
  "mpip_symmetry": (ANKLE_SYMMETRY, None),
}
# The MPIP rows whose predicted against realised cost change is logged at every tick and
# regressed (``eval.calibration``): the channel the row's term acts on (None: the knee channel,
# "muscle": the muscle channel of ``[mpc.cost]``).
CALIBRATED = {
  "mpip_knee": None,
  "mpip_muscle": "muscle",
  "mpip_intact_knee": "knee_contact_vertical_l",
  "mpip_medial_knee": MEDIAL_KNEE_CHANNEL,
}
# The best-fixed-curve rows and the cost each one's curve minimises (``eval.best_curve``).
BEST_FIXED_ROWS = {
  "best_fixed_knee": "knee",
  "best_fixed_muscle": "muscle",
  "best_fixed_intact_knee": "intact_knee",
  "best_fixed_medial_knee": "medial_knee",
}
# The rows only a 3D walker can walk (the planar model has no frontal-plane knee moment).
THREE_D_ROWS = ("mpip_medial_knee", "best_fixed_medial_knee")


def default_config() -> config_lib.Config:
  """The CPU-sized experiment (``configs/table1_sim.toml`` writes the same settings out)."""
  base = config_lib.Config()
  cost = dataclasses.replace(
    base.mpc.cost,
    weights=config_lib.CostWeights(control_change=0.1, control_mahalanobis=3.0),
    knee_channels=("knee_contact_vertical_r",),
    muscle_channels=(PROSTHETIC_MUSCLES,),
    prosthesis_ankle="prosthesis_ankle_angle",
    intact_ankle="ankle_angle_l",
    control=("prosthesis_offset",),
  )
  return dataclasses.replace(
    base,
    name="table1_sim",
    out_dir="runs",
    demos=config_lib.DemosConfig(
      source="walker",
      walkers=96,
      duration=30.0,
      excitation="shape",
    ),
    ip=config_lib.IPConfig(
      channels=DEFAULT_CHANNELS,
      fit=config_lib.FitConfig(basis=config_lib.BasisConfig("vonmises", 10)),
    ),
    filter=dataclasses.replace(base.filter, initial_phase_std=0.25, phase_process_noise=1e-9),
    mpc=dataclasses.replace(
      base.mpc,
      optimizer="fista",
      n_candidates=8,
      iterations=5,
      signal_horizon=0.3,
      control_horizon=0.3,
      learning_rate=0.1,
      cost=cost,
    ),
    eval=dataclasses.replace(
      base.eval,
      mode="closed_loop",
      controllers=tuple(c for c in CONTROLLERS if c not in THREE_D_ROWS),
      walkers=8,
      duration=20.0,
      prosthesis_every=4,
      seed=100,
    ),
    yardstick=config_lib.YardstickConfig(
      walkers=6, duration=20.0, seed=300, population=8, generations=5
    ),
  )


def load_config(path: str | None = None, overrides: Sequence[str] = ()) -> config_lib.Config:
  """`path` (TOML or a resolved JSON) with `overrides`; without a path, :func:`default_config`
  with the overrides."""
  if path is None:
    return config_lib.load_onto(default_config(), overrides)
  return config_lib.load(path, overrides)


def check_config(cfg: config_lib.Config) -> None:
  """What the experiment needs of a config, checked before anything walks.

  Raises:
    ValueError: naming the key.
  """
  if cfg.demos.source == "synthetic":
    raise ValueError("demos.source: Table 1 needs 'walker' demonstrations (or a 'file' of them)")
  if not cfg.mpc.cost.knee_channels or not cfg.mpc.cost.muscle_channels:
    raise ValueError("mpc.cost: Table 1 needs a knee channel and a muscle channel")
  for what, chans in (
    ("mpc.cost.knee_channels", cfg.mpc.cost.knee_channels[:1]),
    ("mpc.cost.muscle_channels", cfg.mpc.cost.muscle_channels[:1]),
  ):
    if cfg.ip.channels and chans[0] not in cfg.ip.channels:
      raise ValueError(f"{what}: {chans[0]!r} is not among ip.channels")
  three_d = [n for n in cfg.eval.controllers if n in THREE_D_ROWS]
  if three_d:  # the closed loop walks walker.params whatever the demonstrations' source
    best_curve.require_3d_walker(cfg, f"eval.controllers: {three_d} need")
  for name in cfg.eval.controllers:
    needs: list[tuple[str, str]] = []
    if name in MPIP_ROWS and MPIP_ROWS[name][1] is not None:
      needs.append(("eval.controllers", str(MPIP_ROWS[name][1])))
    if name == "mpip_symmetry":
      for key in ("prosthesis_ankle", "intact_ankle"):
        ch = getattr(cfg.mpc.cost, key)
        if ch is None:
          raise ValueError(f"mpc.cost.{key}: the mpip_symmetry row needs an ankle angle channel")
        needs.append((f"mpc.cost.{key}", ch))
    for what, channel in needs:
      if cfg.ip.channels and channel not in cfg.ip.channels:
        raise ValueError(f"{what}: row {name!r} needs channel {channel!r} among ip.channels")
  if (
    any(n in BEST_FIXED_ROWS for n in cfg.eval.controllers) and cfg.yardstick.seed == cfg.eval.seed
  ):
    raise ValueError(
      f"yardstick.seed: the best fixed curve is chosen on training walkers; their seed must "
      f"differ from eval.seed ({cfg.eval.seed}), whose walkers exist to report"
    )
  lc = stability.LyapunovConfig()
  if cfg.eval.lds_strides * lc.samples_per_stride < lc.min_points():
    need = -(-lc.min_points() // lc.samples_per_stride)
    raise ValueError(
      f"eval.lds_strides: the Lyapunov exponent needs >= {need} strides "
      f"({lc.min_points()} samples at {lc.samples_per_stride} per stride), got "
      f"{cfg.eval.lds_strides}"
    )


def build_controllers(
  model: IPModel,
  cfg: config_lib.Config,
  control_rate: float,
  body_weight: float = 800.0,
  names: Sequence[str] | None = None,
):
  """The controllers `names` (default: ``cfg.eval.controllers``) by name, each for one walker."""
  names = tuple(cfg.eval.controllers if names is None else names)
  bad = [c for c in names if c not in CONTROLLERS]
  if bad:
    raise ValueError(f"names: unknown controllers {bad}; valid: {list(CONTROLLERS)}")
  ctrl_cfg = controllers.ControllerConfig(control=("prosthesis_offset",), control_rate=control_rate)
  fcfg, fparams = cfg.filter.build(model)
  out = {}
  for name in names:
    if name == "passive":
      out[name] = controllers.passive(model.layout, cfg.eval.passive_offset, ctrl_cfg, model)
    elif name == "quasi_passive":
      qp = controllers.QuasiPassiveConfig(
        amplitude=cfg.demos.quasi_passive, load_channels=("heel_force_r", "toe_force_r")
      )
      out[name] = controllers.quasi_passive(model.layout, qp, body_weight, ctrl_cfg, model)
    elif name == "reactive_ip":
      out[name] = controllers.reactive_ip(model, fcfg, fparams, ctrl_cfg)
    elif name == "impedance":
      fsm = controllers.ImpedanceConfig(
        load_channels=("heel_force_r", "toe_force_r"),
        ankle_channel="prosthesis_ankle_angle",
        ankle_velocity_channel="prosthesis_ankle_velocity",
      )
      out[name] = controllers.impedance(
        model.layout, fsm, controllers.default_impedance_params(body_weight), ctrl_cfg, model
      )
    elif name in BEST_FIXED_ROWS:
      continue  # built by `run` from its search on the training walkers
    else:
      mcfg, mparams = mpc_setup(model, cfg, name)
      out[name] = controllers.mpip(
        model, mcfg, mparams, fcfg, fparams, dataclasses.replace(ctrl_cfg, control=None)
      )
  return out


def mpc_setup(model: IPModel, cfg: config_lib.Config, name: str):
  """``(MPCConfig, MPCParams)`` of the MPIP row `name` (:data:`MPIP_ROWS`): its own term at
  weight 1 (on its knee channel, if the row names one) plus ``[mpc.cost.weights]``'s
  control-change and control-Mahalanobis terms."""
  if name not in MPIP_ROWS:
    raise ValueError(f"name: {name!r} is not an MPIP row; valid: {list(MPIP_ROWS)}")
  term, knee = MPIP_ROWS[name]
  section = cfg.mpc
  if knee is not None:
    section = dataclasses.replace(
      section, cost=dataclasses.replace(section.cost, knee_channels=(knee,))
    )
  w = cfg.mpc.cost.weights
  return section.build(
    model,
    {term: 1.0, CONTROL_CHANGE: w.control_change, CONTROL_MAHALANOBIS: w.control_mahalanobis},
  )


# ---- the experiment -----------------------------------------------------------------------------


def calibration_part(cfg, name: str, run: closed_loop.ClosedLoopRun, path: str) -> dict:
  """Row ``name``'s calibration (``eval.calibration``): each tick's predicted against realised
  change of its cost term, regressed (walker-clustered CI on the slope); written to ``path``
  and plotted to ``<run_dir>/fig_calibration_<name>.png``."""
  import json as json_lib

  channel = CALIBRATED[name] or cfg.mpc.cost.knee_channels[0]
  if channel == "muscle":
    channel = cfg.mpc.cost.muscle_channels[0]
  log = calibration.tick_log(run, channel, term=MPIP_ROWS[name][0])
  reg = calibration.regress(log.predicted_change, log.realised_change, log.walker)
  calibration.plot(
    log, os.path.join(cfg.run_dir, f"fig_calibration_{name}.png"), title=f"{name}: {channel}"
  )
  res = dict(row=name, channel=channel, term=log.term, regression=reg._asdict())
  with open(path, "w") as fh:
    json_lib.dump(res, fh, indent=1, default=float)
  _progress(
    f"{name} calibration: realised = {reg.intercept:.3g} + {reg.slope:.3f} x predicted change "
    f"(slope CI [{reg.slope_ci[0]:.3f}, {reg.slope_ci[1]:.3f}], r {reg.correlation:.2f}, "
    f"{reg.n} ticks)"
  )
  return res


def identification_table(
  cfg, model: IPModel, path: str, ip_fp: str, resume: bool, training=None
) -> dict:
  """The identification table (``eval.identification``) of ``model`` on the training walkers
  of ``[yardstick]`` (``training()``: a ``best_curve.TrainingWalkers`` of ``cfg`` to reuse): its
  principal control directions and the direction of every best fixed curve of this run, about
  the quasi-passive curve; written to ``cfg.run_dir`` and ``path``."""
  import json as json_lib

  found = {}
  for name in BEST_FIXED_ROWS:
    f = os.path.join(os.path.dirname(path), f"{name}.json")
    if name in cfg.eval.controllers and os.path.exists(f):
      found[name] = best_curve.load(f)
  fp = store.identification_fingerprint(cfg, ip_fp, [found[n]["curve"] for n in sorted(found)])
  if resume and os.path.exists(path):
    with open(path) as fh:
      old = json_lib.load(fh)
    if old.get("fingerprint") == fp:
      identification.save(cfg.run_dir, old)
      _progress(f"resumed the identification table from {path}")
      return old
  ys = cfg.yardstick
  _progress(
    f"identification: {ys.identify_directions} principal directions + {len(found)} best "
    f"curves, +-{ys.identify_step} rad on {ys.walkers} training walkers"
  )
  training = best_curve.TrainingWalkers(cfg) if training is None else training()
  base = best_curve.curve(best_curve.quasi_passive_shape(cfg.demos.quasi_passive), training.bounds)
  m = training.measure(base[None])
  ok = m["strides"][0] > 0
  if not ok.any():
    raise ValueError(
      f"yardstick.duration: {ys.duration} s gives no complete stride on any of the "
      f"{ys.walkers} training walkers (the identification needs the mean stride time); "
      "expected a longer walk"
    )
  stride_time = float(np.mean(m["knee"]["stride"][0][ok] / m["knee"]["second"][0][ok]))
  extra = [(n, np.asarray(f["curve"]) - base) for n, f in found.items()]
  res = identification.identify(
    model, training, base, stride_time, ys.identify_directions, ys.identify_step, extra
  )
  res["fingerprint"] = fp
  identification.save(cfg.run_dir, res)
  with open(path, "w") as fh:
    json_lib.dump(res, fh, indent=1, default=float)
  return res


def best_fixed_curve(
  cfg: config_lib.Config, name: str, path: str, resume: bool = False, training=None
) -> dict:
  """The search result of row ``name`` (:data:`BEST_FIXED_ROWS`): read from ``path`` when
  resuming and its settings match, else searched on ``[yardstick]``'s training walkers
  (``training()``: a ``best_curve.TrainingWalkers`` of ``cfg`` to reuse, made only for a
  search) and written there."""
  fp = store.yardstick_fingerprint(cfg, BEST_FIXED_ROWS[name])
  if resume and os.path.exists(path):
    found = best_curve.load(path)
    if found.get("fingerprint") == fp:
      _progress(f"resumed the {name} curve from {path}")
      return found
  walkers = None if training is None else training()
  found = best_curve.search(cfg, BEST_FIXED_ROWS[name], log=_progress, walkers=walkers)
  found["fingerprint"] = fp
  best_curve.save(path, found)
  _progress(
    f"{name}: {found['training_percent']:+.2f}% vs quasi-passive on the training walkers "
    f"({found['evaluations']} curves, {found['wall_s']:.0f} s)"
  )
  return found


def _progress(msg):
  print(msg, file=sys.stderr, flush=True)


def _walk_one(
  cfg, model, name, path, fp, walkers, cl_cfg, ctrls, latent, parts, resume, results, training
):
  """Walk one controller of the table and save its part (``results[name]`` set); ``training()``
  gives the run's shared ``best_curve.TrainingWalkers``."""
  if name in BEST_FIXED_ROWS:
    found = best_fixed_curve(cfg, name, os.path.join(parts, f"{name}.json"), resume, training)
    ctrl = best_curve.make_controller(cfg, walkers, np.asarray(found["curve"]))
    r = closed_loop.run(name, ctrl, walkers, cl_cfg)
    results[name] = results_lib.controller_result(cfg, model, name, r)
    store.save_result(path, results[name], fp)
    return
  r = closed_loop.run(name, ctrls[name], walkers, cl_cfg, model=model, latent=latent)
  results[name] = results_lib.controller_result(cfg, model, name, r)
  store.save_result(path, results[name], fp)
  if name in CALIBRATED:  # after the part is saved: a walk is never lost to its analysis
    calibration_part(cfg, name, r, os.path.join(parts, f"calibration_{name}.json"))


def run(cfg: config_lib.Config, demos: Demonstrations | None = None, resume: bool = False) -> dict:
  """Run the whole experiment; write results under ``cfg.run_dir``; return the summary dict.

  Each controller's stride-level result is written to ``<out_dir>/parts/<controller>.npz`` as
  soon as its walk ends, and the fitted IP to ``parts/ip.npz`` (:mod:`mpipjax.eval.store`).
  With `resume`, the parts already there are reused (their fingerprint must match this run's)
  and only the missing controllers walk: a run cut short resumes, and one table can be built
  over several calls.
  """
  from mpipjax.sim import demos as demos_lib

  check_config(cfg)
  t_start = time.perf_counter()
  os.makedirs(cfg.run_dir, exist_ok=True)
  config_lib.save_resolved(cfg, os.path.join(cfg.run_dir, "config.json"))
  parts = os.path.join(cfg.run_dir, "parts")
  if demos is None and cfg.demos.source == "file":
    demos = demonstrations.from_config(cfg)
  ip_path, ip_fp = os.path.join(parts, "ip.npz"), store.ip_fingerprint(cfg, demos)
  if resume and os.path.exists(ip_path):
    model, correlation = store.load_ip(ip_path, ip_fp)
    _progress(f"[1-2/4] resumed the IP from {ip_path}")
  else:
    if demos is None:
      _progress(f"[1/4] demonstrations: {cfg.demos.walkers} walkers x {cfg.demos.duration:.0f} s")
      demos = demonstrations.from_config(cfg, out=os.path.join(cfg.run_dir, "demos.npz"))
    correlation = demos_lib.offset_load_correlation(demos)
    ipd = data_lib.select_channels(demos, cfg.ip.channels)
    _progress(f"[2/4] fit IP on {len(ipd)} strides, {len(ipd.schema)} channels")
    model = fit(ipd, cfg.ip.fit)
    store.save_ip(ip_path, model, correlation, ip_fp)
  shared: dict = {}

  def training() -> best_curve.TrainingWalkers:  # one for the searches and identification
    if "walkers" not in shared:
      shared["walkers"] = best_curve.TrainingWalkers(cfg)
    return shared["walkers"]

  results, todo = {}, []
  for name in cfg.eval.controllers:
    path, fp = os.path.join(parts, f"{name}.npz"), store.result_fingerprint(cfg, model, name)
    if resume and os.path.exists(path):
      results[name] = store.load_result(path, fp)
    else:
      todo.append((name, path, fp))
  if resume:
    _progress(
      f"resume: {len(results)} controllers from {parts} "
      f"({', '.join(results) or 'none'}), {len(todo)} to walk"
    )
  if todo:
    cl_cfg = closed_loop.config_for(cfg)
    walkers = closed_loop.make_walkers(cl_cfg)
    control_rate = 1.0 / (walkers.control_dt * cfg.eval.prosthesis_every)
    ctrls = build_controllers(
      model, cfg, control_rate, walkers.tm.sensors.total_weight, names=[name for name, _, _ in todo]
    )
    latent = [c for c, g in zip(model.layout.names, model.layout.groups) if g == "latent"]
    _progress(
      f"[3/4] closed loop: {len(todo)} controllers x {cfg.eval.walkers} walkers x "
      f"{cfg.eval.duration:.0f} s, prosthesis at {control_rate:.0f} Hz"
    )
    walked: list[float] = []
    for i, (name, path, fp) in enumerate(todo):
      left = ""
      if walked:
        eta = (len(todo) - i) * sum(walked) / len(walked)
        left = f", about {eta / 60:.0f} min left at {sum(walked) / len(walked):.0f} s each so far"
      _progress(f"controller {i + 1} of {len(todo)}: {name}{left}")
      tic = time.perf_counter()
      _walk_one(
        cfg,
        model,
        name,
        path,
        fp,
        walkers,
        cl_cfg,
        ctrls,
        latent,
        parts,
        resume,
        results,
        training,
      )
      walked.append(time.perf_counter() - tic)
  results = {name: results[name] for name in cfg.eval.controllers}
  if cfg.yardstick.identify_directions:
    identification_table(
      cfg, model, os.path.join(parts, "identification.json"), ip_fp, resume, training
    )
  _progress("[4/4] metrics, table, figures")
  summary = report.tabulate(cfg, results, correlation, echo=False)
  summary["fit_rmse"] = reconstruction_report(model)
  summary["calibration"] = {}
  for name in CALIBRATED:
    cal = os.path.join(parts, f"calibration_{name}.json")
    if name in cfg.eval.controllers and os.path.exists(cal):
      with open(cal) as fh:
        summary["calibration"][name] = json.load(fh)["regression"]
  summary["wall_s"] = time.perf_counter() - t_start
  with open(os.path.join(cfg.run_dir, "summary.json"), "w") as f:
    json.dump(summary, f, indent=1, default=float)
  try:
    report.figures(cfg, model, results, mpc_setup(model, cfg, "mpip_knee"))
  except ImportError as e:  # matplotlib is a dependency; say so if an install lacks it
    _progress(f"figures skipped: {e}")
  head = headline_lib.headline(results, summary)
  headline_lib.save(os.path.join(cfg.run_dir, headline_lib.FILE), head)
  files = sorted(f for f in os.listdir(cfg.run_dir) if os.path.isfile(os.path.join(cfg.run_dir, f)))
  lines = [f"Table 1 ({cfg.eval.walkers} walkers x {cfg.eval.duration:g} s per controller):"]
  lines += headline_lib.closing_lines(head, files)
  lines += _reference_comparison(cfg, head)
  print("\n".join(lines), flush=True)
  _progress(f"done in {summary['wall_s']:.0f} s; results in {cfg.run_dir} (table: table1.md)")
  return summary


def _reference_comparison(cfg: config_lib.Config, head: dict) -> list[str]:
  """The run's headline numbers against the committed reference (``experiments/results/
  <name>/headline.json``), also written to ``comparison.json`` in the run directory."""
  ref_dir = headline_lib.reference_dir(cfg.name)
  if os.path.realpath(ref_dir) == os.path.realpath(cfg.run_dir):
    return [f"(this run wrote the reference itself: {ref_dir})"]
  try:
    ref = headline_lib.load(os.path.join(ref_dir, headline_lib.FILE))
  except ValueError as e:
    return [f"no comparison with the reference: {e}"]
  if ref is None:
    return [f"no reference results for {cfg.name!r} at {ref_dir}"]
  rows = headline_lib.compare(head, ref)
  with open(os.path.join(cfg.run_dir, "comparison.json"), "w") as f:
    json.dump({"reference": ref_dir, "rows": rows}, f, indent=1)
  return [f"Against the reference ({ref_dir}):"] + headline_lib.format_comparison(rows)
