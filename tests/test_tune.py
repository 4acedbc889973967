"""The walker tuner (`mpipjax.tune`): its config, its cost's named terms, a CMA-ES stage and
resuming one from its checkpoint."""

import ast
import dataclasses
import importlib.util
import json
import os

import numpy as np
import pytest

from mpipjax import config as config_lib
from mpipjax.tune import cost as cost_lib
from mpipjax.tune.config import TuneConfig, TuneCostConfig, TuneCostWeights, parse_stage

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
START = os.path.join(ROOT, "mpipjax", "data", "walker_intact.json")

# experiments/tune_walker.py's argparse defaults before the tuner moved into mpipjax.tune
# (flag dest: default), and the TuneConfig field each maps onto.
OLD_DEFAULTS = {
  "start_scale": ("start_scale", ""),
  "stages": ("stages", "intact,cont:0.25,cont:0.5,cont:0.75,cont:1.0,amputee"),
  "popsize": ("population", 32),
  "rollouts": ("rollouts", 3),
  "sigma": ("sigma", 0.07),
  "duration": ("duration", 10.0),
  "max_generations": ("max_generations", 60),
  "min_generations": ("min_generations", 1),
  "time_budget": ("time_budget", 1e9),
  "threads": ("threads", None),
  "engine": ("engine", "mujoco"),
  "chunk_seconds": ("chunk_seconds", 2.0),
  "timestep": ("timestep", 0.002),
  "control_dt": ("control_dt", 0.01),
  "stiffness": ("stiffness", 225.0),
  "v_lo": ("cost.v_lo", 1.0),
  "v_hi": ("cost.v_hi", 1.4),
  "joint_sd": ("joint_sd", 0.02),
  "speed_frac": ("speed_frac", 0.05),
  "qp_amplitude": ("qp_amplitude", 0.1),
  "random_offset": ("random_offset", 0.05),
  "excitation": ("excitation", "offset"),
  "shape_amplitude": ("shape_amplitude", 0.05),
  "offset_bounds": ("offset_bounds", (-0.2, 0.2)),
  "torque_limit": ("torque_limit", None),
  "impratio": ("impratio", 1.0),
  "knee_weight": ("cost.weights.knee_load", 0.0),
  "knee_target": ("cost.knee_target", 4.0),
  "grf_weight": ("cost.weights.grf", 0.0),
  "grf_target": ("cost.grf_target", 1.3),
  "load_percentile": ("cost.load_percentile", 98.0),
  "asym_weight": ("cost.weights.asymmetry", 0.0),
  "asym_target": ("cost.asym_target", 0.2),
  "stride_sd_weight": ("cost.weights.stride_sd", 0.0),
  "stride_sd_target": ("cost.stride_sd_target", 0.01),
  "keep_ok": ("keep_ok", False),
  "seed": ("seed", 0),
  "checkpoint_every": ("checkpoint_every", 5),
  "final_rollouts": ("final_rollouts", 8),
}


def _field(cfg, path: str):
  for part in path.split("."):
    cfg = getattr(cfg, part)
  return cfg


def _script():
  """experiments/tune_walker.py as a module (it is a script, not a package module)."""
  path = os.path.join(ROOT, "experiments", "tune_walker.py")
  spec = importlib.util.spec_from_file_location("tune_walker_script", path)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


# ---- config ----------------------------------------------------------------------------------
def test_config_defaults_are_the_old_flag_defaults():
  cfg = TuneConfig()
  for dest, (path, old) in OLD_DEFAULTS.items():
    new = _field(cfg, path)
    if dest == "stages":
      new = ",".join(new)
    assert new == old and type(new) is type(old), (dest, path, new, old)
  # the script's flags: the same defaults, mapped onto the same config
  script = _script()
  args = script.parser().parse_args(["--start", "s.json", "--out", "o"])
  for dest, (_, old) in OLD_DEFAULTS.items():
    assert getattr(args, dest) == old, dest
  assert script.config_from_args(args) == TuneConfig(start="s.json", out_dir="o")
  flags = ["--start", "s.json", "--out", "o", "--popsize", "8", "--stages", "intact,cont:0.5"]
  flags += ["--knee-weight", "2", "--asym-target", "0.1", "--keep-ok", "--threads", "3"]
  cfg = script.config_from_args(script.parser().parse_args(flags))
  assert cfg.population == 8 and cfg.stages == ("intact", "cont:0.5") and cfg.keep_ok
  assert cfg.cost.weights.knee_load == 2.0 and cfg.cost.asym_target == 0.1 and cfg.threads == 3


def test_script_flags_map_onto_their_fields_once():
  """One table (``FLAGS``) gives each flag its default and its field: parsing no flags over any
  defaults gives those defaults back, and each flag sets its own field alone."""
  script = _script()
  paths = [path for _, path, _ in script.FLAGS]
  assert len(set(paths)) == len(paths) and set(paths) == {p for p, _ in OLD_DEFAULTS.values()} | {
    "start",
    "out_dir",
  }
  d = TuneConfig(
    start="s.json",
    out_dir="o",
    stages=("intact", "robust"),
    population=12,
    threads=2,
    keep_ok=True,
    cost=TuneCostConfig(v_lo=0.9, weights=TuneCostWeights(grf=2.0)),
  )
  assert script.config_from_args(script.parser(d).parse_args([]), d) == d
  args = script.parser(d).parse_args(["--grf-weight", "3", "--v-hi", "1.6"])
  assert script.config_from_args(args, d) == dataclasses.replace(
    d,
    cost=dataclasses.replace(
      d.cost, v_hi=1.6, weights=dataclasses.replace(d.cost.weights, grf=3.0)
    ),
  )
  # fields checked against each other see the new values together
  args = script.parser(d).parse_args(["--timestep", "0.001", "--control-dt", "0.005"])
  cfg = script.config_from_args(args, d)
  assert (cfg.timestep, cfg.control_dt) == (0.001, 0.005)


def test_script_reads_the_config_trees_tune_section(tmp_path, monkeypatch):
  """``tune_walker.py --config F`` takes its defaults from ``[tune]``; flags still win."""
  script = _script()
  path = tmp_path / "t.toml"
  path.write_text(
    '[tune]\nstart = "s.json"\nout_dir = "o"\npopulation = 12\nkeep_ok = true\n'
    "[tune.cost.weights]\nalive = 50.0\n"
  )
  seen = []
  monkeypatch.setattr(script.tune, "run", seen.append)
  monkeypatch.setattr(script.jax.config, "update", lambda *a: None)  # no platform switch here
  script.main(["--config", str(path), "--set", "tune.rollouts=2", "--sigma", "0.3"])
  cfg = seen[0]
  assert (cfg.start, cfg.out_dir, cfg.population, cfg.rollouts) == ("s.json", "o", 12, 2)
  assert cfg.keep_ok and cfg.sigma == 0.3 and cfg.cost.weights.alive == 50.0


@pytest.mark.parametrize(
  "kwargs, message",
  [
    (dict(population=0), "tune.population: expected an integer >= 4, got 0"),
    (dict(population=3), "tune.population: expected an integer >= 4, got 3"),
    (dict(population=8.0), "tune.population: expected an integer >= 4"),
    (dict(rollouts=0), "tune.rollouts: expected a positive integer, got 0"),
    (dict(max_generations=-1), "tune.max_generations: expected an integer >= 0"),
    (dict(checkpoint_every=0), "tune.checkpoint_every: expected a positive integer"),
    (dict(final_rollouts=-2), "tune.final_rollouts: expected an integer >= 0"),
    (dict(threads=0), "tune.threads: expected a positive integer"),
    (dict(sigma=0.0), "tune.sigma: expected a positive number"),
    (dict(duration=float("nan")), "tune.duration: expected a positive number"),
    (dict(joint_sd=-0.1), "tune.joint_sd: expected a number >= 0"),
    (dict(control_dt=0.003), "tune.control_dt: expected a multiple of timestep"),
    (dict(engine="gpu"), "tune.engine: expected 'mujoco' or 'mjx'"),
    (dict(stages=()), "tune.stages: expected a non-empty list"),
    (dict(stages="intact"), "tune.stages: expected a non-empty list"),
    (dict(stages=("intact", "walk")), "tune.stages: stage 'walk': expected one of"),
    (dict(stages=("cont:1.5",)), r"tune.stages: stage 'cont:1.5': expected cont:<a>"),
    (dict(stages=("cont:x",)), r"tune.stages: stage 'cont:x': expected cont:<a>"),
    (dict(start_scale="1_VAS_FG"), "tune.start_scale: expected NAME=F"),
    (dict(start_scale="1_VAS_FG=a"), "tune.start_scale: expected NAME=F"),
    (dict(keep_ok=1), "tune.keep_ok: expected true or false"),
    (dict(seed=1.5), "tune.seed: expected an integer"),
    (dict(excitation="knots"), "tune.excitation: expected 'offset' or 'shape'"),
    (dict(offset_bounds=(0.1, 0.2)), r"tune.offset_bounds: expected \[lo, hi\] with lo < 0 < hi"),
    (dict(offset_bounds=(-0.1,)), r"tune.offset_bounds: expected \[lo, hi\]"),
    (dict(torque_limit=0.0), "tune.torque_limit: expected a positive number"),
    (dict(impratio=0.5), r"tune.impratio: expected a number in \[1, 100\]"),
    (dict(impratio=float("nan")), "tune.impratio: expected a positive number"),
    (dict(impratio=2.0), r"tune.impratio: only the 3D stages .* \['intact', 'cont:0.25'"),
    (dict(shape_amplitude=-0.1), "tune.shape_amplitude: expected a number >= 0"),
  ],
)
def test_config_rejects_bad_values_naming_the_field(kwargs, message):
  with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
    TuneConfig(**kwargs)


def test_powered_world_settings_reach_the_robust_stage():
  """``torque_limit``, ``offset_bounds``, ``excitation`` and ``stiffness`` (a powered prosthesis,
  ``configs/table1_sim_powered.toml``'s ``[tune]``) reach the stage's actuator and its training
  prosthesis; the script's flags parse onto them."""
  import mujoco

  from mpipjax.tune import stages

  script = _script()
  flags = ["--start", "s.json", "--out", "o", "--stiffness", "450", "--torque-limit", "150"]
  flags += ["--offset-bounds=-0.25,0.15", "--excitation", "shape", "--shape-amplitude", "0.04"]
  flags += ["--qp-amplitude", "0.2", "--engine", "mujoco", "--stages", "robust", "--threads", "1"]
  cfg = script.config_from_args(script.parser().parse_args(flags))
  assert (cfg.torque_limit, cfg.offset_bounds, cfg.excitation) == (150.0, (-0.25, 0.15), "shape")
  with pytest.raises(SystemExit):
    script.parser().parse_args(flags + ["--offset-bounds", "0.1"])
  stage = stages.make_stage("robust", cfg)
  m, a = stage.tm.model, stage.tm.spring_actuator
  assert a == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "prosthesis_ankle_r")
  np.testing.assert_allclose(m.actuator_gainprm[a, 0], 450.0)
  assert m.actuator_forcelimited[a]
  np.testing.assert_allclose(m.actuator_forcerange[a], [-150.0, 150.0])
  pol = stage.offset_policy(7, None)
  assert pol.excitation == "shape" and pol.shape.amplitude == 0.04
  assert tuple(pol.bounds) == (-0.25, 0.15) and pol.qp == 0.2
  # the paper's passive prosthesis (the defaults): no torque limit, the offset excitation
  stage = stages.make_stage(
    "robust", dataclasses.replace(cfg, torque_limit=None, excitation="offset")
  )
  assert not stage.tm.model.actuator_forcelimited[stage.tm.spring_actuator]
  assert stage.offset_policy(7, None).excitation == "offset"


@pytest.mark.parametrize(
  "build, message",
  [
    (lambda: TuneCostConfig(v_hi=0.9), "tune.cost.v_hi: expected a speed above v_lo"),
    (lambda: TuneCostConfig(v_lo=0.0), "tune.cost.v_lo: expected a positive number"),
    (lambda: TuneCostConfig(load_percentile=101.0), "tune.cost.load_percentile: expected a"),
    (lambda: TuneCostConfig(knee_target=-1.0), "tune.cost.knee_target: expected a number >= 0"),
    (lambda: TuneCostWeights(knee_load=float("inf")), "tune.cost.weights.knee_load: expected"),
  ],
)
def test_cost_config_rejects_bad_values_naming_the_field(build, message):
  with pytest.raises(ValueError, match=message):
    build()


def test_config_from_dict_builds_it_and_rejects_unknown_keys():
  data = {
    "start": "a.json",
    "stages": ["intact", "cont:0.5"],
    "population": 8,
    "threads": None,
    "engine": "mjx",
    "duration": 5,
    "cost": {"v_lo": 0.9, "weights": {"knee_load": 1, "alive": 50.0}},
  }
  cfg = config_lib.from_dict(TuneConfig, data)
  assert cfg == TuneConfig(
    start="a.json",
    stages=("intact", "cont:0.5"),
    population=8,
    engine="mjx",
    duration=5.0,
    cost=TuneCostConfig(v_lo=0.9, weights=TuneCostWeights(knee_load=1.0, alive=50.0)),
  )
  assert config_lib.from_dict(TuneConfig, config_lib.to_dict(cfg)) == cfg
  with pytest.raises(ValueError, match="unknown config key 'popsize'"):
    config_lib.from_dict(TuneConfig, {"popsize": 8})
  with pytest.raises(ValueError, match="unknown config key 'cost.weights.knee'"):
    config_lib.from_dict(TuneConfig, {"cost": {"weights": {"knee": 1.0}}})
  with pytest.raises(ValueError, match="engine: expected one of 'mujoco', 'mjx'"):
    config_lib.from_dict(TuneConfig, {"engine": "gpu"})
  with pytest.raises(ValueError, match="tune.population: expected an integer >= 4, got 2"):
    config_lib.from_dict(TuneConfig, {"population": 2})


def _imports(path: str, top_level_only: bool) -> set[str]:
  with open(path) as f:
    tree = ast.parse(f.read())
  nodes = tree.body if top_level_only else list(ast.walk(tree))
  out = set()
  for node in nodes:
    if isinstance(node, ast.Import):
      out |= {a.name for a in node.names}
    elif isinstance(node, ast.ImportFrom) and node.module == "mpipjax":  # its modules by name
      out |= {f"mpipjax.{a.name}" for a in node.names}
    elif isinstance(node, ast.ImportFrom):
      out.add(node.module)
  return out


def test_config_module_imports_only_the_standard_library():
  # a config reader imports mpipjax.tune.config (and so mpipjax.tune) without JAX or MuJoCo;
  # its value checks live in mpipjax.config_checks, a leaf module of the standard library
  tune_dir = os.path.join(ROOT, "mpipjax", "tune")
  assert _imports(os.path.join(tune_dir, "config.py"), False) <= {
    "__future__",
    "dataclasses",
    "math",
    "typing",
    "mpipjax.config_checks",
  }
  assert _imports(os.path.join(ROOT, "mpipjax", "config_checks.py"), False) <= {
    "__future__",
    "math",
  }
  assert _imports(os.path.join(tune_dir, "__init__.py"), True) <= {
    "__future__",
    "mpipjax.tune.config",
  }
  import mpipjax.tune
  from mpipjax.tune import cmaes

  assert mpipjax.tune.run is cmaes.run and mpipjax.tune.run_stage is cmaes.run_stage
  with pytest.raises(AttributeError, match="no attribute 'nope'"):
    mpipjax.tune.nope  # noqa: B018


def test_parse_stage():
  assert parse_stage("intact") == ("intact", None)
  assert parse_stage("robust") == ("robust", None)
  assert parse_stage("cont:0.25") == ("cont", 0.25)
  assert parse_stage("cont:1") == ("cont", 1.0)
  for bad in ("cont:", "cont:-0.1", "cont:nan", "Intact", ""):
    with pytest.raises(ValueError, match="stage"):
      parse_stage(bad)


# ---- cost ------------------------------------------------------------------------------------
def _summary(n=200, seed=0):
  """Rollout summaries that put every term on both sides of its kink."""
  rng = np.random.default_rng(seed)
  T = 10.0
  alive = np.where(rng.random(n) < 0.5, T, rng.uniform(0.2, T, n))
  return cost_lib.RolloutSummary(
    duration=T,
    time_alive=alive,
    distance=rng.uniform(-0.5, 16.0, n),
    speed=rng.uniform(0.3, 2.0, n),
    effort=rng.uniform(0.0, 0.3, n),
    strides_per_s=rng.uniform(0.6, 1.5, n),
    knee_load=rng.uniform(0.0, 8.0, (n, 2)),
    grf=rng.uniform(0.0, 2.5, (n, 2)),
    asymmetry=rng.uniform(-0.6, 0.6, n),
    stride_sd=rng.uniform(0.0, 0.05, (n, 2)),
  )


def _documented(s, v_lo, v_hi, w_k, L_t, w_g, G_t, w_a, A_t, w_s, S_t):
  """The cost as the tuner's docstring writes it, in its written order."""
  T, t_alive, x, v = s.duration, s.time_alive, s.distance, s.speed
  vc, w = 0.5 * (v_lo + v_hi), 0.5 * (v_hi - v_lo)
  J = (
    100 * (1 - t_alive / T)
    + 20 * (1 - np.minimum(1, np.clip(x / (v_lo * T), 0, None)))
    + 10 * (np.maximum(np.abs(v - vc) - w, 0) / 0.2) ** 2
    + 10 * s.effort
    + 5 * np.maximum(s.strides_per_s - 1.05, 0)
  )
  return (
    J
    + w_k * np.sum(np.maximum(s.knee_load - L_t, 0), 1)
    + w_g * np.sum(np.maximum(s.grf - G_t, 0), 1)
    + w_a * np.maximum(np.abs(s.asymmetry) - A_t, 0)
    + w_s * np.sum(np.maximum(s.stride_sd - S_t, 0), 1)
  )


def test_cost_terms_are_the_weights_fields():
  assert cost_lib.TERM_NAMES == tuple(f.name for f in dataclasses.fields(TuneCostWeights))


def test_default_cost_is_the_documented_formula():
  s = _summary()
  c = TuneCostConfig()
  J = cost_lib.rollout_cost(s, c)
  # the realism terms are off by default
  np.testing.assert_array_equal(J, _documented(s, 1.0, 1.4, 0, 4.0, 0, 1.3, 0, 0.2, 0, 0.01))
  assert J.shape == (200,) and np.all(J >= 0) and J.max() > 50  # falls cost
  # with the realism terms on and other targets: still the formula, float for float
  c = TuneCostConfig(
    weights=TuneCostWeights(knee_load=0.5, grf=3.0, asymmetry=10.0, stride_sd=100.0),
    v_lo=0.9,
    v_hi=1.3,
    knee_target=3.0,
    grf_target=1.2,
    asym_target=0.1,
    stride_sd_target=0.02,
  )
  J2 = cost_lib.rollout_cost(s, c)
  np.testing.assert_array_equal(
    J2, _documented(s, 0.9, 1.3, 0.5, 3.0, 3.0, 1.2, 10.0, 0.1, 100, 0.02)
  )
  assert np.all(J2 > _documented(s, 0.9, 1.3, 0, 3.0, 0, 1.2, 0, 0.1, 0, 0.02) - 1e-12)


def test_cost_is_the_weighted_sum_of_its_named_terms():
  s = _summary(seed=1)
  weights = TuneCostWeights(alive=3.0, distance=0.0, effort=2.0, grf=1.5, stride_sd=7.0)
  values = cost_lib.terms(s, TuneCostConfig())
  assert set(values) == set(cost_lib.TERM_NAMES)
  expected = sum(getattr(weights, n) * values[n] for n in cost_lib.TERM_NAMES)
  np.testing.assert_allclose(cost_lib.total(values, weights), expected, rtol=1e-12)
  np.testing.assert_array_equal(values["alive"], 1 - s.time_alive / s.duration)
  np.testing.assert_array_equal(values["knee_load"], np.sum(np.maximum(s.knee_load - 4.0, 0), 1))
  ok = cost_lib.passes(s, TuneCostConfig())
  np.testing.assert_array_equal(ok, (s.time_alive >= s.duration - 1e-6) & (s.speed >= 0.9))
  with pytest.raises(ValueError, match="values: expected the terms"):
    cost_lib.total({"alive": values["alive"]}, weights)


# ---- CMA-ES ----------------------------------------------------------------------------------
# A tiny stage: 4 candidates x 1 rollout of 1 s of the intact walker, whose committed start
# walks faster than the band (1.5 m/s > 1.4): CMA-ES slows it within the first generations.
def _tiny(out_dir, checkpoint_every=1):
  return TuneConfig(
    start=START,
    stages=("intact",),
    out_dir=str(out_dir),
    population=4,
    rollouts=1,
    duration=1.0,
    min_generations=3,
    max_generations=3,
    final_rollouts=0,
    checkpoint_every=checkpoint_every,
    threads=1,
  )


@pytest.fixture(scope="module")
def tiny_stage(tmp_path_factory):
  pytest.importorskip("evosax")
  import orbax.checkpoint as ocp

  from mpipjax.tune import cmaes, stages

  out = tmp_path_factory.mktemp("tune_stage")
  cfg = _tiny(out, checkpoint_every=100)  # the same numbers, no checkpoints
  stage = stages.make_stage("intact", cfg)
  gens = []
  mgr = ocp.CheckpointManager(str(out / "ckpt"))
  res = cmaes.run_stage(
    stage,
    0,
    stages.encode(stages.load_start(START), stage.symmetric),
    cfg,
    mgr,
    say=lambda s: None,
    on_generation=gens.append,
  )
  return res, gens, stage


def test_cmaes_stage_improves_on_its_start(tiny_stage):
  res, gens, _ = tiny_stage
  assert [g["generation"] for g in gens] == [0, 1, 2]
  assert res.first_generation == 0 and res.generation == 3
  assert res.record["generations"] == 3 and res.record["evaluations"] == 12
  best = [g["best_cost"] for g in gens]
  assert best == sorted(best, reverse=True)  # the best so far never gets worse
  # and CMA-ES finds a better walker than the start within 3 generations
  assert best[-1] < res.start_cost - 0.1, (res.start_cost, best)
  assert res.record["best_cost"] == best[-1] and res.record["reached"]


def test_cmaes_stage_resumes_from_its_checkpoint(tmp_path, tiny_stage):
  pytest.importorskip("evosax")
  from mpipjax import tune

  _, uninterrupted, stage = tiny_stage
  cfg = _tiny(tmp_path)
  built = lambda name, c: stage  # the fixture's stage, its rollouts compiled already

  class Stop(Exception):
    pass

  def stop_after_first(g):
    if g["generation"] == 0:
      raise Stop  # as if killed after generation 0's checkpoint

  with pytest.raises(Stop):
    tune.run(cfg, say=lambda s: None, on_generation=stop_after_first, make_stage=built)
  with open(tmp_path / "resume.json") as f:
    assert json.load(f)["generation"] == 0
  gens = []
  summary = tune.run(cfg, say=lambda s: None, on_generation=gens.append, make_stage=built)
  # the generation count goes on from the checkpoint: generations 1 and 2, not 0, 1, 2
  assert [g["generation"] for g in gens] == [1, 2]
  assert summary[0]["generations"] == 2
  # from the restored CMA-ES state: the same candidates as the uninterrupted stage
  for g, u in zip(gens, uninterrupted[1:]):
    assert g["mean_cost"] == pytest.approx(u["mean_cost"], rel=1e-9)
    assert g["generation_min"] == pytest.approx(u["generation_min"], rel=1e-9)
  rows = (tmp_path / "progress.tsv").read_text().splitlines()
  assert [r.split("\t")[1] for r in rows if not r.startswith("stage")] == ["0", "1", "2"]
  assert os.path.exists(tmp_path / "walker_intact.json")
  with open(tmp_path / "resume.json") as f:
    assert json.load(f)["stage"] == 1  # the stage reached its bar: a rerun would skip it
