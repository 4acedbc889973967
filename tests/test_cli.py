"""The `mpipjax` command: simulate -> train -> export -> evaluate on the tiny config, --help,
errors that name the key."""

import json
import os
import re
import subprocess
import sys

import jax
import numpy as np
import pytest

from mpipjax import bench, checkpoint, cli, config
from mpipjax.export import DeviceController

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(ROOT, "configs", "tiny.toml")


@pytest.fixture
def restore_x64():
  """The CLI sets jax_enable_x64 from the config; put it back for the other tests."""
  before = jax.config.jax_enable_x64
  yield
  jax.config.update("jax_enable_x64", before)


def _run(*argv):
  return cli.main([str(a) for a in argv])


def test_simulate_train_export_evaluate_end_to_end(tmp_path, restore_x64, capsys):
  base = ["-c", TINY, "--set", f"out_dir={tmp_path}"]
  run = tmp_path / "tiny"
  assert _run("simulate", "--synthetic", *base) == 0
  assert (run / "demos.npz").is_file() and (run / "demos.config.json").is_file()

  before = jax.config.jax_enable_x64
  assert _run("train", *base) == 0
  assert jax.config.jax_enable_x64 == before  # x64 held for the command alone
  with jax.enable_x64(True):  # tiny.toml: x64 = true, the fit ran in float64
    assert checkpoint.load_model(run / "checkpoint").model.weight_mean.dtype == np.float64
  ck = checkpoint.load_model(run / "checkpoint")
  assert ck.model.layout.n_basis == 6 and ck.model.basis.kind == "vonmises"  # from tiny.toml
  assert ck.config["ip"]["fit"]["basis"]["n_basis"] == 6
  assert ck.metadata["n_demos"] == 12 and len(ck.metadata["demos_sha256"]) == 64
  assert "knee_force" in capsys.readouterr().out  # the reconstruction report
  with pytest.raises(ValueError, match="already has step 0"):  # no silent overwrite ...
    checkpoint.save_model(run / "checkpoint", ck.model)
  assert _run("train", *base, "--overwrite") == 0  # ... unless asked

  assert _run("export", *base) == 0
  ctl = DeviceController.load(run / "controller.npz")
  assert ctl.header["mpc"]["iterations"] == 30 and ctl.header["mpc"]["n_candidates"] == 8
  assert ctl.header["metadata"]["checkpoint_step"] == 0
  assert ctl.observed == ("heel_force", "toe_force", "thigh_angle", "ankle_angle")

  assert _run("evaluate", *base) == 0
  result = json.loads((run / "evaluation" / "evaluation.json").read_text())
  assert result["ticks"] == 2 * 80
  assert result["phase_rmse"] < 0.05  # the filter tracks the held-out walk
  cmd = result["commands"]["ankle_offset"]
  assert cmd["finite"] and cmd["in_bounds"]
  assert result["counters"]["unobserved_nonfinite"] > 0  # eval.nan_rate glitches were seen
  knee = result["channel_rmse"]["knee_force"]
  assert knee["group"] == "latent" and knee["rmse"] < knee["signal_sd"]  # better than a constant
  # Every run wrote its resolved config, and it reads back to the same config.
  resolved = config.load(run / "evaluation" / "config.json")
  assert resolved == config.load(TINY, [f"out_dir={tmp_path}"])
  for f in ("demos.config.json", "checkpoint.config.json", "controller.config.json"):
    assert config.load(run / f) == resolved


def test_overrides_reach_the_run_and_bad_ones_name_the_key(tmp_path, restore_x64, capsys):
  out = tmp_path / "d.npz"
  assert _run("simulate", "--synthetic", "-c", TINY, "--set", "demos.n_demos=3", "--out", out) == 0
  from mpipjax.data import Demonstrations

  assert len(Demonstrations.load_npz(out)) == 3
  capsys.readouterr()
  assert _run("train", "-c", TINY, "--set", "ip.fit.basis.nbasis=4") == 2
  err = capsys.readouterr().err
  assert "unknown config key 'ip.fit.basis.nbasis'" in err and "['kind', 'n_basis', 'width']" in err
  assert _run("train", "-c", TINY, "--set", "ip.fit.ridge=lots") == 2
  assert "fit.ridge: expected float, got 'lots'" in capsys.readouterr().err
  assert _run("export", "-c", TINY, "--checkpoint", tmp_path / "nowhere") == 2
  assert "no such directory" in capsys.readouterr().err
  assert _run("evaluate", "-c", TINY, "--controller", tmp_path / "missing.npz") == 2
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and "--controller: no controller file at" in err
  assert "mpipjax export" in err
  assert _run("evaluate", "-c", TINY, "--controller", out) == 2  # a demos file is no controller
  assert (
    "format 'mpipjax.demonstrations', expected 'mpipjax.frozen_controller'"
    in capsys.readouterr().err
  )


@pytest.mark.parametrize(
  "command", ["simulate", "train", "export", "evaluate", "sweep", "bench", "reproduce"]
)
def test_every_subcommand_has_help(command, capsys):
  with pytest.raises(SystemExit) as e:
    cli.main([command, "--help"])
  assert e.value.code == 0
  out = capsys.readouterr().out
  assert out.startswith(f"usage: mpipjax {command}")
  if command not in ("bench",):
    assert "--set KEY=VALUE" in out and "--config" in out


def test_reproduce_runs_the_table_with_overrides_and_resume(monkeypatch):
  from mpipjax.paper import table1

  seen = []
  monkeypatch.setattr(table1, "run", lambda cfg, demos, resume: seen.append((cfg, demos, resume)))
  assert cli.main(["reproduce", "--set", "eval.walkers=2", "--resume"]) == 0
  cfg, demos, resume = seen[0]
  assert resume and demos is None
  assert cfg == config.load_onto(table1.default_config(), ["eval.walkers=2"])
  assert cli.main(["reproduce", "--set", "eval.walkers=0"]) == 2  # a bad value: named, exit 2


def test_bench_names_the_available_benchmarks(capsys):
  names = bench.names()
  assert {"closed_loop", "enkf", "mpc", "runtime", "scaling", "sim", "tune_walker"} <= set(names)
  with pytest.raises(SystemExit, match=re.escape(f"no benchmark 'nope'; available: {names}")):
    cli.main(["bench", "nope"])
  with pytest.raises(SystemExit, match=re.escape(f"name a benchmark; available: {names}")):
    cli.main(["bench"])


def test_the_3d_benchmarks_refuse_a_start_of_the_wrong_world_before_timing(monkeypatch):
  monkeypatch.chdir(ROOT)
  with pytest.raises(ValueError, match="--start: only with --world 3d"):
    bench.main("sim")(["--start", "x.json"])
  with pytest.raises(ValueError, match=r"--start: .* is a planar set .* walks a 3D world"):
    bench.main("tune_walker")(["--stage", "frontal:1"])
  s3 = os.path.join("experiments", "results", "tune3d", "walker_frontal_1_torsion.json")
  with pytest.raises(ValueError, match=r"--start: .* is a 3D set .* walks a planar world"):
    bench.main("tune_walker")(["--stage", "amputee", "--start", s3])
  with pytest.raises(ValueError, match="stage 'nope'"):
    bench.main("tune_walker")(["--stage", "nope"])


@pytest.mark.parametrize("name", bench.names())
def test_each_benchmark_parses_help_without_running(name, capsys, monkeypatch):
  """Every registered benchmark's ``main`` imports and parses its own flags (``--help`` exits 0
  before anything runs), from the CLI and alone; its script in experiments/ only calls it."""
  monkeypatch.chdir(ROOT)
  main = bench.main(name)
  with pytest.raises(SystemExit) as e:
    main(["--help"])
  assert e.value.code == 0
  assert capsys.readouterr().out.startswith(f"usage: mpipjax bench {name}")
  with pytest.raises(SystemExit) as e:
    cli.main(["bench", name, "--", "--help"])
  assert e.value.code == 0
  assert capsys.readouterr().out.startswith(f"usage: mpipjax bench {name}")
  script = open(os.path.join(ROOT, "experiments", f"bench_{name}.py")).read()
  assert f"from mpipjax.bench import {name}\n" in script
  assert f"sys.exit({name}.main(sys.argv[1:]))" in script and "sys.path" not in script


def test_runtime_benchmark_runs_in_a_fresh_process_once_numpy_is_loaded(monkeypatch):
  """Its single-thread settings act only before NumPy and JAX load: loaded here (as in the
  mpipjax command), its main hands the same flags to ``python -m mpipjax.bench.runtime``."""
  from mpipjax.bench import runtime

  seen = []
  monkeypatch.setattr(runtime.subprocess, "call", lambda cmd, env: seen.append((cmd, env)) or 3)
  assert cli.main(["bench", "runtime", "--", "--ticks", "5", "--models", "synthetic"]) == 3
  cmd, env = seen[0]
  assert cmd == [sys.executable, "-m", "mpipjax.bench.runtime", "--ticks", "5", "--models"] + [
    "synthetic"
  ]
  assert env["PYTHONPATH"].split(os.pathsep)[0] == ROOT


def test_benchmark_script_runs_without_path_edits():
  env = dict(os.environ, PYTHONPATH=os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")]))
  out = subprocess.run(
    [sys.executable, os.path.join(ROOT, "experiments", "bench_runtime.py"), "--help"],
    capture_output=True,
    text=True,
    timeout=120,
    env=env,
  )
  assert out.returncode == 0, out.stderr
  assert out.stdout.startswith("usage: mpipjax bench runtime") and "--ticks" in out.stdout


def test_entry_point_runs_as_a_module():
  out = subprocess.run(
    [sys.executable, "-m", "mpipjax.cli", "--help"],
    capture_output=True,
    text=True,
    timeout=120,
    cwd=ROOT,
  )
  assert out.returncode == 0, out.stderr
  for command in ("simulate", "train", "export", "evaluate", "sweep", "bench", "reproduce"):
    assert command in out.stdout
