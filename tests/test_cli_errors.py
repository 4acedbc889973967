"""Bad inputs to the `mpipjax` command, one of each kind: a one-line message naming the argument
or file and a non-zero exit, never a traceback and never a silently wrong result."""

import json
import os
import re

import jax
import numpy as np
import pytest

from mpipjax import cli
from mpipjax.data import Demonstrations
from mpipjax.export import DeviceController

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(ROOT, "configs", "tiny.toml")
DEVICE = os.path.join(ROOT, "configs", "device.toml")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
  """A tiny pipeline's folder: demos.npz, checkpoint/, controller.npz."""
  before = jax.config.jax_enable_x64
  out = tmp_path_factory.mktemp("cli")
  base = ["-c", TINY, "--set", f"out_dir={out}"]
  for argv in (["simulate", "--synthetic"], ["train"], ["export"]):
    assert cli.main(argv + base) == 0
  jax.config.update("jax_enable_x64", before)
  return out / "tiny"


def _bad_files(d, tmp):
  """Demonstrations files broken in each way, by name."""
  with np.load(d / "demos.npz") as f:
    arrs = {k: f[k] for k in f.files}
  header = json.loads(arrs["header"].tobytes())
  files = {}

  def npz(name, **edit):
    p = tmp / f"{name}.npz"
    np.savez(p, **dict(arrs, **edit))
    files[name] = p

  for key in ("schema", "sample_rate"):
    h = {k: v for k, v in header.items() if k != key}
    npz(f"no_{key}", header=np.frombuffer(json.dumps(h).encode(), np.uint8))
  npz("float_lengths", lengths=arrs["lengths"].astype(float))
  npz("header_not_json", header=np.frombuffer(b"{nope", np.uint8))
  npz("header_a_list", header=np.frombuffer(b"[1, 2]", np.uint8))
  npz("samples_1d", samples=arrs["samples"].ravel())
  raw = (d / "demos.npz").read_bytes()
  (tmp / "truncated.npz").write_bytes(raw[: len(raw) // 2])
  files["truncated"] = tmp / "truncated.npz"
  (tmp / "empty.npz").write_bytes(b"")
  files["empty"] = tmp / "empty.npz"
  np.save(tmp / "array.npy", np.zeros(3))
  files["npy"] = tmp / "array.npy"
  files["missing"] = tmp / "missing.npz"
  files["folder"] = tmp
  demos = Demonstrations.load_npz(d / "demos.npz")
  big = [a.copy() for a in demos.trajectories]
  for a in big:
    a[:, demos.schema.names.index("ankle_offset")] = 1e300  # finite, but its covariance is not
  Demonstrations(demos.schema, tuple(big), demos.sample_rate).save_npz(tmp / "huge.npz")
  files["huge_control"] = tmp / "huge.npz"
  return files


# (argv after the base, the message it must print); {d}: the run folder, {t}: tmp_path,
# {<name>}: a broken demonstrations file of `_bad_files`.
CASES = {
  # demonstrations files
  "demos missing": (["train", "--demos", "{missing}"], "--demos: no such file"),
  "demos a folder": (["train", "--demos", "{folder}"], "is a folder"),
  "demos truncated": (["train", "--demos", "{truncated}"], "truncated.npz: unreadable"),
  "demos empty": (["train", "--demos", "{empty}"], "is not an NPZ file"),
  "demos .npy": (["train", "--demos", "{npy}"], "is not an NPZ file"),
  "demos no schema": (["train", "--demos", "{no_schema}"], "header has no 'schema'"),
  "demos no rate": (["train", "--demos", "{no_sample_rate}"], "header has no 'sample_rate'"),
  "demos float lengths": (["train", "--demos", "{float_lengths}"], "lengths must be a 1-D int"),
  "demos header json": (["train", "--demos", "{header_not_json}"], "header is not valid JSON"),
  "demos header list": (["train", "--demos", "{header_a_list}"], "header is not a JSON object"),
  "demos samples 1d": (["train", "--demos", "{samples_1d}"], r"samples must be a \(T, D\)"),
  "non-finite fit": (
    ["train", "--demos", "{huge_control}", "--out", "{t}/huge_ckpt"],
    r"is not finite in .*\(channels \['ankle_offset'\]\)",
  ),
  # configs and overrides
  "config missing": (["train", "-c", "{t}/none.toml"], "config: no such file"),
  "config not toml": (["train", "-c", "{npy}"], "not valid TOML"),
  "set syntax": (["train", "--set", "nonsense"], "--set 'nonsense': expected key.sub=value"),
  "unknown key": (["train", "--set", "sim.offset=inf"], "unknown config key 'sim'"),
  "wrong type": (["train", "--set", "ip.fit.ridge=lots"], "fit.ridge: expected float"),
  "float count": (["train", "--set", "ip.fit.basis.n_basis=1.5"], "ip.fit.basis.n_basis"),
  "negative count": (["train", "--set", "ip.fit.basis.n_basis=-3"], "ip.fit.basis.n_basis"),
  "bad channel": (["train", "--set", "ip.channels=['bogus']"], "ip.channels: unknown channel"),
  "nan phase mean": (
    ["export", "--set", "filter.initial_phase_mean=nan"],
    "filter.initial_phase_mean: expected a finite number",
  ),
  "nan eval offset": (["evaluate", "--set", "eval.offset=nan"], "eval.offset: expected a finite"),
  "negative sweep noise": (
    ["sweep", "--set", "sweep.noise_scale=[-1.0]"],
    r"sweep.noise_scale: values must be >= 0",
  ),
  # checkpoints and controller files
  "checkpoint missing": (["export", "--checkpoint", "{t}/nowhere"], "no such directory"),
  "checkpoint of another config": (
    ["export", "-c", DEVICE, "--checkpoint", "{d}/checkpoint", "--out", "{t}/cross.npz"],
    r"other \[ip\] settings than this config .*ip.fit.basis.n_basis: 6 vs 10",
  ),
  "controller missing": (["evaluate", "--controller", "{t}/no.npz"], "no controller file"),
  "controller .npy": (["evaluate", "--controller", "{npy}"], "unreadable or corrupt"),
  "controller truncated": (["evaluate", "--controller", "{truncated}"], "unreadable or corrupt"),
  "controller is demos": (["evaluate", "--controller", "{d}/demos.npz"], "format 'mpipjax.demo"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_one_line_and_a_nonzero_exit(case, run_dir, tmp_path, capsys):
  before = jax.config.jax_enable_x64
  files = _bad_files(run_dir, tmp_path)
  argv, message = CASES[case]
  fill = dict({k: str(v) for k, v in files.items()}, d=str(run_dir), t=str(tmp_path))
  argv = [a.format(**fill) for a in argv]
  if "-c" not in argv:
    argv += ["-c", TINY]
  argv += ["--set", f"out_dir={run_dir.parent}"]  # the run's files are the defaults
  capsys.readouterr()
  rc = cli.main(argv)
  jax.config.update("jax_enable_x64", before)
  captured = capsys.readouterr()
  assert rc == 2, (case, captured.err)
  assert "Traceback" not in captured.err, captured.err
  last = captured.err.splitlines()[-1]  # progress lines may come before it
  assert captured.err.endswith(last + "\n") and last.startswith(f"mpipjax {argv[0]}: error: ")
  assert re.search(message, last), captured.err
  # nothing silently written: no checkpoint of a non-finite fit, no cross-config controller
  assert not (tmp_path / "huge_ckpt").exists() and not (tmp_path / "cross.npz").exists()
  assert not (run_dir / "sweep.csv").exists()


def test_inf_sensor_gate_exports_as_documented(run_dir, tmp_path, capsys):
  out = tmp_path / "c.npz"
  argv = ["export", "-c", TINY, "--checkpoint", str(run_dir / "checkpoint"), "--out", str(out)]
  assert cli.main(argv + ["--set", "export.sensor_gate=inf"]) == 0
  ctl = DeviceController.load(out)
  assert ctl.header["safety"]["sensor_gate"] == "inf" and np.all(np.isinf(ctl.sensor_hi))
  assert ctl.header["metadata"]["config"]["export"]["sensor_gate"] == "inf"


def test_simulate_out_writes_exactly_the_path_printed(tmp_path, capsys):
  for out in (tmp_path / "x", tmp_path / "y.npz"):
    assert cli.main(["simulate", "--synthetic", "-c", TINY, "--out", str(out)]) == 0
    printed = capsys.readouterr().out.split(" -> ")[1].split(" (")[0]
    assert os.path.isfile(printed) and printed.endswith(".npz")
    assert sorted(p.name for p in tmp_path.glob(f"{out.stem}*.npz")) == [f"{out.stem}.npz"]


def test_an_unforeseen_exception_is_still_one_line(monkeypatch, capsys):
  def broken(args, cfg):
    raise RuntimeError("something\nunforeseen")

  monkeypatch.setattr(cli, "cmd_config_show", broken)
  assert cli.main(["config", "show"]) == 1
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and "RuntimeError: something unforeseen (unexpected" in err
  monkeypatch.setenv("MPIPJAX_TRACEBACK", "1")
  with pytest.raises(RuntimeError):
    cli.main(["config", "show"])
