"""The command line around the gait-lab import: `mpipjax import` then `train`, the one-line
errors of `train --demos`, `--version`, `config show [--keys]`, the viewer's display error."""

import dataclasses
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from mpipjax import checkpoint, cli, config, config_text
from mpipjax.gaitlab import csvfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(ROOT, "configs", "tiny.toml")

MAPPING = """
[ip.fit.basis]
n_basis = 5

[gaitlab.strides]
force = "heel_force"
threshold = 50.0
off_threshold = 20.0

[[gaitlab.channels]]
name = "heel_force"
source = "heel_force"
unit = "N"

[[gaitlab.channels]]
name = "thigh_angle"
source = "thigh_angle"
unit = "rad"

[[gaitlab.channels]]
name = "knee_force"
group = "latent"
source = "knee_force"
unit = "N"

[[gaitlab.channels]]
name = "ankle_offset"
group = "control"
source = "ankle_offset"
unit = "rad"
"""


@pytest.fixture
def restore_x64():
  before = jax.config.jax_enable_x64
  yield
  jax.config.update("jax_enable_x64", before)


def _trials(folder, n=2, rate=100.0):
  """`n` CSV trials of 5 strides (1.0-1.2 s) of a sinusoidal gait."""
  folder.mkdir()
  rng = np.random.default_rng(0)
  for k in range(n):
    lengths = rng.integers(100, 120, size=5)
    strikes = np.concatenate([[20], 20 + np.cumsum(lengths)])
    t = np.arange(strikes[-1] + 30) / rate
    phase = np.interp(np.arange(t.size), strikes, np.arange(strikes.size)) % 1.0
    stance = phase < 0.6
    force = np.where(stance, 200 + 500 * np.sin(np.pi * phase / 0.6), 0.0)
    force[: strikes[0]] = 0.0
    cols = {
      "heel_force": force,
      "thigh_angle": 20 * np.cos(2 * np.pi * phase),
      "knee_force": 1.5 * force + 100 * np.sin(2 * np.pi * phase),
      "ankle_offset": 0.02 * np.sin(2 * np.pi * phase),
    }
    units = {"heel_force": "N", "thigh_angle": "deg", "knee_force": "N", "ankle_offset": "rad"}
    csvfile.write(folder / f"trial{k}.csv", t, cols, units)


def test_import_then_train(tmp_path, restore_x64, capsys):
  cfg_path = tmp_path / "lab.toml"
  cfg_path.write_text(f'name = "lab"\nout_dir = "{tmp_path}"\n' + MAPPING)
  _trials(tmp_path / "trials")
  out = tmp_path / "lab" / "demos.npz"
  assert cli.main(["import", "-c", str(cfg_path), str(tmp_path / "trials")]) == 0
  printed = capsys.readouterr().out
  assert "trial0.csv: " in printed and "5 strides" in printed
  assert "import: 10 strides of 4 channels at 100 Hz" in printed
  assert out.is_file() and (tmp_path / "lab" / "demos.config.json").is_file()
  assert config.load(tmp_path / "lab" / "demos.config.json") == config.load(cfg_path)
  assert cli.main(["train", "-c", str(cfg_path), "--demos", str(out)]) == 0
  ck = checkpoint.load_model(tmp_path / "lab" / "checkpoint")
  assert ck.model.layout.names == ("heel_force", "thigh_angle", "knee_force", "ankle_offset")
  assert ck.metadata["n_demos"] == 10


def _one_line_error(capsys, argv, *needles):
  assert cli.main(argv) == 2
  err = capsys.readouterr().err.strip()
  assert "\n" not in err and "Traceback" not in err, err
  for n in needles:
    assert n in err, err
  return err


def test_train_demos_that_is_no_npz_is_a_one_line_error(tmp_path, capsys):
  _trials(tmp_path / "trials", n=1)
  base = ["train", "-c", TINY, "--set", f"out_dir={tmp_path}", "--demos"]
  _one_line_error(
    capsys,
    base + [str(tmp_path / "nope.npz")],
    "mpipjax train: error: --demos: no such file",
    "expected a demonstrations NPZ",
    "mpipjax import",
  )
  _one_line_error(
    capsys,
    base + [str(tmp_path / "trials")],
    "--demos:",
    "is a folder; expected a demonstrations NPZ file",
    f"mpipjax import {tmp_path / 'trials'} --out demos.npz",
  )
  _one_line_error(
    capsys,
    base + [str(tmp_path / "trials" / "trial0.csv")],
    "is not an NPZ file (.csv file)",
    "mpipjax import",
  )
  np.savez(tmp_path / "other.npz", x=np.zeros(3))
  _one_line_error(capsys, base + [str(tmp_path / "other.npz")], "not a demonstrations file")


def test_import_errors_are_one_line(tmp_path, capsys):
  _trials(tmp_path / "trials", n=1)
  cfg_path = tmp_path / "lab.toml"
  cfg_path.write_text(MAPPING.replace('source = "thigh_angle"', 'source = "thigh"'))
  _one_line_error(
    capsys,
    ["import", "-c", str(cfg_path), str(tmp_path / "trials"), "--out", str(tmp_path / "d.npz")],
    "mpipjax import: error: gaitlab.channels[1] ('thigh_angle').source: no signal 'thigh'",
  )
  _one_line_error(
    capsys, ["import", "-c", str(cfg_path), str(tmp_path / "nope.c3d")], "no such file"
  )


def test_version(capsys):
  with pytest.raises(SystemExit) as info:
    cli.main(["--version"])
  assert info.value.code == 0
  assert capsys.readouterr().out.strip().startswith("mpipjax 0.")


def test_config_show_prints_a_config_that_reads_back(tmp_path, capsys):
  setting = 'gaitlab.channels=[{name="a", source="b", unit="N"}]'
  argv = ["config", "show", "-c", TINY, "--set", setting, "--set", "gaitlab.rate=50"]
  assert cli.main(argv) == 0
  text = capsys.readouterr().out
  assert "[[gaitlab.channels]]" in text and "# threads: none" in text
  (tmp_path / "shown.toml").write_text(text)
  want = config.load(TINY, [setting, "gaitlab.rate=50"])
  assert config.load(tmp_path / "shown.toml") == want
  assert config.load(tmp_path / "shown.toml") != config.load(TINY)


def _leaves(cls, prefix=""):
  out = []
  for f in dataclasses.fields(cls):
    v = getattr(cls, f.name)
    if dataclasses.is_dataclass(v):
      out += _leaves(v, prefix + f.name + ".")
    else:
      out.append(prefix + f.name)
  return out


def test_config_show_keys_lists_every_key_with_its_meaning(capsys):
  assert cli.main(["config", "show", "--keys"]) == 0
  text = capsys.readouterr().out
  names = [ln.split(" = ")[0] for ln in text.splitlines() if not ln.startswith(" ")]
  leaves = _leaves(config.Config())
  channel_keys = [f"gaitlab.channels[].{f.name}" for f in dataclasses.fields(config.ImportChannel)]
  assert set(names) == (set(leaves) - {"gaitlab.channels"}) | set(channel_keys)
  # every key's meaning comes from its section's docstring: none is missing
  keys = config_text.keys(config.Config())
  assert [k.name for k in keys if k.meaning == config_text.UNDOCUMENTED] == []
  meaning = dict((k.name, k.meaning) for k in keys)
  assert meaning["gaitlab.strides.threshold"].startswith("force (N) above which a foot")
  assert meaning["sweep.noise_scale"].startswith("traced settings")  # a grouped entry
  assert "gaitlab.strides.threshold = 20.0  (float)" in text


def test_viewer_without_a_display_points_to_save(monkeypatch):
  code = (
    "import sys; from mpipjax.sim import view; sys.platform = 'linux'; view.main(['--variant', "
    "'amputee'])"
  )
  env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
  env["PYTHONPATH"] = ROOT
  res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
  assert res.returncode == 1
  assert "no display" in res.stderr and "--save PATH" in res.stderr
  assert "Traceback" not in res.stderr


def test_the_readme_example_session_imports_with_its_config(tmp_path, capsys):
  from mpipjax.data import Demonstrations
  from mpipjax.gaitlab import example

  example.write_session(tmp_path / "trials", trials=2, strides=3)
  cfg = os.path.join(ROOT, "configs", "gaitlab_example.toml")
  out = tmp_path / "demos.npz"
  assert cli.main(["import", "-c", cfg, str(tmp_path / "trials"), "--out", str(out)]) == 0
  assert "(from events), 3 strides" in capsys.readouterr().out
  demos = Demonstrations.load_npz(out)
  assert len(demos) == 6 and demos.schema.groups.count("latent") == 1
  knee = np.concatenate(demos.channel("knee_force"))
  grf = np.concatenate(demos.channel("grf_vertical_r"))
  # the knee carries the GRF less the foot and shank's weight (~46 N) and inertia
  assert 0.8 * grf.max() < knee.max() < grf.max()
