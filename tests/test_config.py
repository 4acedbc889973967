"""Configs: TOML onto frozen dataclasses, --set overrides, errors that name the key."""

import glob
import os

import pytest

from mpipjax import config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_defaults_and_toml_sections(tmp_path):
  path = tmp_path / "c.toml"
  path.write_text(
    'name = "x"\n[fit]\nridge = 1\n[fit.basis]\nkind = "vonmises"\nn_basis = 7\n'
    '[filter]\nensemble_size = 12\ninit = "prior"\n'
  )
  cfg = config.load(path)
  assert cfg.name == "x"
  assert cfg.fit.basis.kind == "vonmises" and cfg.fit.basis.n_basis == 7
  assert cfg.fit.ridge == 1.0 and isinstance(cfg.fit.ridge, float)  # int accepted for float
  assert cfg.fit.shrinkage == config.FitConfig().shrinkage  # untouched keys keep defaults
  assert cfg.filter.filter_config().ensemble_size == 12
  assert cfg == config.load(path)  # frozen, comparable


def test_overrides_are_parsed_to_the_field_type():
  cfg = config.load(
    None,
    [
      "fit.basis.n_basis=12",
      "fit.basis.width=0.3",
      "fit.cyclic=false",
      "filter.update=stochastic",
      "filter.ensemble_size=none",
      "eval.observed=['heel_force', 'toe_force']",
      "name=run 1",
    ],
  )
  assert cfg.fit.basis.n_basis == 12 and cfg.fit.basis.width == 0.3
  assert cfg.fit.cyclic is False
  assert cfg.filter.update == "stochastic" and cfg.filter.ensemble_size is None
  assert cfg.eval.observed == ("heel_force", "toe_force")
  assert cfg.name == "run 1"
  # Later overrides win.
  assert config.load(None, ["seed=1", "seed=2"]).seed == 2


@pytest.mark.parametrize(
  "override, message",
  [
    (
      "fit.basis.nbasis=3",
      r"unknown config key 'fit.basis.nbasis'; valid keys in \[fit.basis\]: "
      r"\['kind', 'n_basis', 'width'\]",
    ),
    ("fitt.ridge=1", r"unknown config key 'fitt'; valid keys: \['name', "),
    ("fit.ridge=abc", r"fit.ridge: expected float, got 'abc'"),
    ("fit.basis.n_basis=2.5", r"fit.basis.n_basis: expected int, got 2.5"),
    ("fit.cyclic=1", r"fit.cyclic: expected bool, got 1"),
    (
      "fit.basis.kind=fourier",
      r"fit.basis.kind: expected one of 'gaussian', 'vonmises', "
      r"'polynomial', got 'fourier'",
    ),
    ("fit=3", r"fit: is a table; set one of its keys \['basis', "),
    ("fit.ridge.x=3", r"'fit.ridge' is not a table"),
    ("sim.n_demos=0", r"sim: n_demos: expected a positive value"),
    ("filter.wrap_pull=2", r"filter: wrap_pull: expected a number in \[0, 1\]"),
    ("novalue", r"expected key.sub=value"),
  ],
)
def test_bad_overrides_name_the_key(override, message):
  with pytest.raises(ValueError, match=message):
    config.load(None, [override])


def test_unknown_key_and_wrong_type_in_a_file(tmp_path):
  bad = tmp_path / "bad.toml"
  bad.write_text("[fit]\nridgee = 1.0\n")
  with pytest.raises(ValueError, match=r"unknown config key 'fit.ridgee'; valid keys in \[fit\]"):
    config.load(bad)
  bad.write_text("[fit]\nbasis = 3\n")
  with pytest.raises(ValueError, match=r"fit.basis: expected a table"):
    config.load(bad)
  bad.write_text("[eval]\nobserved = ['a', 2]\n")
  with pytest.raises(ValueError, match=r"eval.observed\[1\]: expected str, got 2"):
    config.load(bad)
  bad.write_text("[fit\n")
  with pytest.raises(ValueError, match="not valid TOML"):
    config.load(bad)
  with pytest.raises(ValueError, match="no such file"):
    config.load(tmp_path / "missing.toml")


def test_resolved_config_round_trips(tmp_path):
  cfg = config.load(None, ["fit.basis.width=0.2", "eval.observed=['heel_force']", "seed=5"])
  path = config.save_resolved(cfg, tmp_path / "out" / "config.json")
  assert config.load(path) == cfg
  assert config.load(path, ["seed=6"]).seed == 6


# configs/table1_sim*.toml and sweep.toml map onto mpipjax.table1 / mpipjax.sweep's classes.
MINE = [
  p
  for p in sorted(glob.glob(os.path.join(ROOT, "configs", "*.toml")))
  if not os.path.basename(p).startswith(("table1_sim", "sweep"))
]


@pytest.mark.parametrize("path", MINE, ids=os.path.basename)
def test_committed_configs_load(path):
  assert isinstance(config.load(path), config.Config)


def test_mpc_section_defaults_are_the_library_defaults():
  from mpipjax import mpc

  m, lib = config.MPCSection(), mpc.MPCConfig()
  for f in (
    "prediction",
    "n_candidates",
    "iterations",
    "optimizer",
    "quadrature_order",
    "quadrature_panels",
    "grid_size",
    "unroll",
  ):
    assert getattr(m, f) == getattr(lib, f), f
  params = mpc.default_params(None, lib)
  for f in m._PARAMS:
    assert getattr(m, f) == pytest.approx(float(getattr(params, f)), rel=1e-6), f
  assert config.CostWeights().as_dict() == mpc.DEFAULT_COST
  assert config.COST_TERMS == __import__("mpipjax.costs", fromlist=["x"]).BUILTIN_TERMS
