"""Configs: TOML onto frozen dataclasses, --set overrides, errors that name the key."""

import dataclasses
import glob
import inspect
import os
import subprocess
import sys

import numpy as np
import pytest

from mpipjax import config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_defaults_and_toml_sections(tmp_path):
  path = tmp_path / "c.toml"
  path.write_text(
    'name = "x"\n[ip.fit]\nridge = 1\n[ip.fit.basis]\nkind = "gaussian"\nn_basis = 7\n'
    '[filter]\nensemble_size = 12\ninit = "prior"\n'
  )
  cfg = config.load(path)
  assert cfg.name == "x"
  assert cfg.ip.fit.basis.kind == "gaussian" and cfg.ip.fit.basis.n_basis == 7
  assert cfg.ip.fit.ridge == 1.0 and isinstance(cfg.ip.fit.ridge, float)  # int accepted for float
  assert cfg.ip.fit.shrinkage == config.FitConfig().shrinkage  # untouched keys keep defaults
  assert cfg.filter.filter_config().ensemble_size == 12
  assert cfg == config.load(path)  # frozen, comparable


def test_overrides_are_parsed_to_the_field_type():
  cfg = config.load(
    None,
    [
      "ip.fit.basis.n_basis=12",
      "ip.fit.basis.width=0.3",
      "ip.fit.cyclic=false",
      "filter.update=stochastic",
      "filter.ensemble_size=none",
      "eval.observed=['heel_force', 'toe_force']",
      "name=run 1",
    ],
  )
  assert cfg.ip.fit.basis.n_basis == 12 and cfg.ip.fit.basis.width == 0.3
  assert cfg.ip.fit.cyclic is False
  assert cfg.filter.update == "stochastic" and cfg.filter.ensemble_size is None
  assert cfg.eval.observed == ("heel_force", "toe_force")
  assert cfg.name == "run 1"
  # Later overrides win.
  assert config.load(None, ["seed=1", "seed=2"]).seed == 2


def test_nested_section_errors_name_the_key_once():
  for override, key in [
    ("mpc.cost.weights.control_change=-1", "mpc.cost.weights.control_change"),
    ("ip.fit.basis.n_basis=0", "ip.fit.basis.n_basis"),
    ("ip.fit.ridge=-1", "ip.fit.ridge"),
    ("demos.n_demos=0", "demos.n_demos"),
  ]:
    with pytest.raises(ValueError) as e:
      config.load(None, [override])
    assert str(e.value).startswith(key + ": ") and str(e.value).count(key) == 1, str(e.value)


@pytest.mark.parametrize(
  "override, message",
  [
    (
      "ip.fit.basis.nbasis=3",
      r"unknown config key 'ip.fit.basis.nbasis'; valid keys in \[ip.fit.basis\]: "
      r"\['kind', 'n_basis', 'width'\]",
    ),
    ("fitt.ridge=1", r"unknown config key 'fitt'; valid keys: \['name', "),
    ("ip.fit.ridge=abc", r"ip.fit.ridge: expected float, got 'abc'"),
    ("ip.fit.basis.n_basis=2.5", r"ip.fit.basis.n_basis: expected int, got 2.5"),
    ("ip.fit.cyclic=1", r"ip.fit.cyclic: expected bool, got 1"),
    (
      "ip.fit.basis.kind=fourier",
      r"ip.fit.basis.kind: expected one of 'gaussian', 'vonmises', "
      r"'polynomial', got 'fourier'",
    ),
    ("ip=3", r"ip: is a table; set one of its keys \['channels', 'fit'\]"),
    ("ip.fit.ridge.x=3", r"'ip.fit.ridge' is not a table"),
    ("demos.n_demos=0", r"demos.n_demos: expected a positive value"),
    ("filter.wrap_pull=2", r"filter.wrap_pull: expected a number in \[0, 1\]"),
    ("filter.initial_phase_mean=nan", r"filter.initial_phase_mean: expected a finite number"),
    ("mpc.signal_horizon=1.5", r"mpc.signal_horizon: expected a phase horizon in \(0, 1\]"),
    (
      "mpc.cost.weights.control_change=-1",
      r"mpc.cost.weights.control_change: expected a value >= 0",
    ),
    ("world.spring_stiffness=0", r"world.spring_stiffness: expected a positive number"),
    ("world.offset_bounds=[0.1, -0.1]", r"world.offset_bounds: expected \[lo, hi\] with lo < hi"),
    ("demos.source=file", r"demos.path: source = 'file' needs the path"),
    ("sweep.noise_scale=[]", r"sweep.noise_scale: needs at least one value"),
    ("sweep.signal_horizon=[1.5]", r"sweep.signal_horizon: values must lie in \(0, 1\]"),
    ("eval.controllers=['passive', 'pid']", r"eval.controllers: unknown \['pid'\]"),
    ("name=a/b", r"name: expected a run name without '/'"),
    ("novalue", r"expected key.sub=value"),
  ],
)
def test_bad_overrides_name_the_key(override, message):
  with pytest.raises(ValueError, match=message):
    config.load(None, [override])


def test_unknown_key_and_wrong_type_in_a_file(tmp_path):
  bad = tmp_path / "bad.toml"
  bad.write_text("[ip.fit]\nridgee = 1.0\n")
  with pytest.raises(
    ValueError, match=r"unknown config key 'ip.fit.ridgee'; valid keys in \[ip.fit\]"
  ):
    config.load(bad)
  bad.write_text("[ip.fit]\nbasis = 3\n")
  with pytest.raises(ValueError, match=r"ip.fit.basis: expected a table"):
    config.load(bad)
  bad.write_text("[eval]\nobserved = ['a', 2]\n")
  with pytest.raises(ValueError, match=r"eval.observed\[1\]: expected str, got 2"):
    config.load(bad)
  bad.write_text("[ip\n")
  with pytest.raises(ValueError, match="not valid TOML"):
    config.load(bad)
  with pytest.raises(ValueError, match="no such file"):
    config.load(tmp_path / "missing.toml")


def test_resolved_config_round_trips(tmp_path):
  cfg = config.load(None, ["ip.fit.basis.width=0.2", "eval.observed=['heel_force']", "seed=5"])
  path = config.save_resolved(cfg, tmp_path / "out" / "config.json")
  assert config.load(path) == cfg
  assert config.load(path, ["seed=6"]).seed == 6


CONFIGS = sorted(glob.glob(os.path.join(ROOT, "configs", "*.toml")))


@pytest.mark.parametrize("path", CONFIGS, ids=os.path.basename)
def test_committed_configs_load(path):
  assert isinstance(config.load(path), config.Config)


def test_default_toml_writes_out_the_defaults():
  assert config.load(os.path.join(ROOT, "configs", "default.toml")) == config.Config()


def test_reading_a_config_imports_no_jax():
  code = "import sys, mpipjax.config as c; c.load(None); print('jax' in sys.modules)"
  res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
  assert res.returncode == 0, res.stderr[-2000:]
  assert res.stdout.strip() == "False"


def test_library_defaults_are_the_config_defaults():
  """The Python API without arguments runs what a config file without the section runs."""
  from mpipjax import costs, enkf, mpc
  from mpipjax.basis import BasisConfig
  from mpipjax.primitives import FitConfig

  f, m = config.FilterSection(), config.MPCSection()
  assert enkf.FilterConfig() == f.filter_config()
  assert inspect.signature(enkf.update).parameters["method"].default == f.update == "sqrt"
  assert inspect.signature(enkf.filter).parameters["method"].default == f.update
  assert inspect.signature(enkf.step).parameters["method"].default == f.update
  model = _tiny_model()
  params = enkf.default_params(model)
  for k, v in f.param_values().items():
    assert float(getattr(params, k)) == pytest.approx(v, rel=1e-6), k
  assert mpc.MPCConfig() == m.mpc_config()
  lib = mpc.default_params(None, mpc.MPCConfig())
  for k, v in m.param_values().items():
    assert float(getattr(lib, k)) == pytest.approx(v, rel=1e-6), k
  assert config.CostWeights().as_dict() == mpc.DEFAULT_COST
  assert config.COST_TERMS == costs.BUILTIN_TERMS
  assert costs.CostConfig() == config.CostSection().cost_config()
  assert BasisConfig is config.BasisConfig and FitConfig is config.FitConfig


def test_build_assembles_filter_and_mpc_from_the_tree():
  from mpipjax import mpc

  cfg = config.load(
    None,
    [
      "filter.update=stochastic",
      "filter.noise_scale=2.0",
      "mpc.n_candidates=3",
      "mpc.signal_horizon=0.4",
      "mpc.cost.weights.muscle_force_reduction=0.5",
    ],
  )
  model = _tiny_model()
  fcfg, fparams = cfg.filter.build(model)
  assert fcfg.update == "stochastic" and float(fparams.noise_scale) == 2.0
  mcfg, mparams = cfg.mpc.build(model)
  assert mcfg.n_candidates == 3 and float(mparams.signal_horizon) == pytest.approx(0.4)
  names = list(mcfg.cost.term_names)
  w = np.asarray(mparams.cost_weights)
  assert w[names.index("muscle_force_reduction")] == 0.5
  assert w[names.index("knee_force_reduction")] == 1.0
  # Table 1's rows replace the weights
  _, only = cfg.mpc.build(model, {"muscle_force_reduction": 1.0})
  assert np.asarray(only.cost_weights)[names.index("knee_force_reduction")] == 0.0
  assert isinstance(mparams, mpc.MPCParams)


def _tiny_model():
  from mpipjax import synthetic
  from mpipjax.primitives import fit

  return fit(
    synthetic.cyclic_demos(6, mean_length=40), config.FitConfig(config.BasisConfig("vonmises", 4))
  )


def test_world_stiffness_reaches_the_actuator():
  from mpipjax.sim import demos as walks
  from mpipjax.sim import model as model_lib
  from mpipjax.sim import walker as walker_lib

  _, meta = walker_lib.load_params("amputee")
  cfg = config.load(None, ["world.spring_stiffness=450", "world.offset_bounds=[-0.25, 0.15]"])
  mc = walks.model_config_for(meta, cfg.world)
  assert mc.ankle_stiffness == 450.0 and mc.offset_bounds == (-0.25, 0.15)
  m = model_lib.build_model(mc)
  tuned = model_lib.build_model(walks.model_config_for(meta))
  # the spring is a position actuator: gain k, bias -k (N·m/rad)
  assert 450.0 in m.actuator_gainprm[:, 0] and 450.0 not in tuned.actuator_gainprm[:, 0]
  assert -450.0 in m.actuator_biasprm[:, 1]
  # none keeps the stiffness the walker set was tuned on
  assert walks.model_config_for(meta).ankle_stiffness == float(meta.get("ankle_stiffness", 225.0))


RESULT_CONFIGS = sorted(glob.glob(os.path.join(ROOT, "experiments", "results", "*", "config.json")))


def test_result_configs_are_found():
  names = {os.path.basename(os.path.dirname(p)) for p in RESULT_CONFIGS}
  assert {
    "table1_sim",
    "table1_sim_large_offset_excitation",
    "table1_sim_control_change_0",
  } <= names


@pytest.mark.parametrize(
  "path", RESULT_CONFIGS, ids=[os.path.basename(os.path.dirname(p)) for p in RESULT_CONFIGS]
)
def test_every_result_config_loads(path, monkeypatch):
  """Every resolved config.json under experiments/results/ loads into the current tree and names
  its own folder as the run's (``out_dir/name``); a Table 1 one passes the experiment's checks."""
  from mpipjax.paper import table1

  monkeypatch.chdir(ROOT)
  cfg = config.load(path)
  assert os.path.normpath(cfg.run_dir) == os.path.relpath(os.path.dirname(path), ROOT)
  if os.path.basename(os.path.dirname(path)).startswith("table1_"):
    table1.check_config(cfg)


def test_the_committed_tables_configs_are_their_toml_files():
  """The CPU default (and the large table, where committed) were made with
  configs/table1_sim{,_large}.toml."""
  for name in ("table1_sim", "table1_sim_large"):
    if name != "table1_sim" and not os.path.isdir(
      os.path.join(ROOT, "experiments", "results", name)
    ):
      continue  # the large table is re-measured on a GPU; its previous setup's results are kept
    made = config.load(os.path.join(ROOT, "experiments", "results", name, "config.json"))
    toml = config.load(os.path.join(ROOT, "configs", f"{name}.toml"))
    # runs go to runs/<name>/; the reference was written with out_dir = "experiments/results"
    assert toml.out_dir == "runs" and made.out_dir == "experiments/results", name
    assert dataclasses.replace(made, out_dir=toml.out_dir) == toml, name
