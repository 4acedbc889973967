"""Every `mpipjax` command written in the README and in the config files' headers parses and
resolves its config (flags known, config keys valid, files named exist): what a user copies
works up to the computation itself; the README's command-line chain runs end to end on tiny
overrides. The other computations are tested on tiny inputs elsewhere (test_cli, test_table1,
test_sweep)."""

import glob
import os
import re
import shlex

import pytest

from mpipjax import bench, cli, config
from mpipjax.paper import table1

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _commands():
  """`(where, argv)` of every `mpipjax ...` command in the README's code blocks and in the
  config headers (`&&` chains split; a trailing comment or `[--flag]` dropped)."""
  found = []
  readme = open(os.path.join(ROOT, "README.md")).read()
  lines = [
    ("README.md", ln)
    for block in re.findall(r"```bash\n(.*?)```", readme, re.S)
    for ln in block.splitlines()
  ]
  for path in sorted(glob.glob(os.path.join(ROOT, "configs", "*.toml"))):
    for ln in open(path).read().splitlines():
      if ln.startswith("#") and "mpipjax " in ln:
        lines.append((os.path.basename(path), ln.lstrip("# ")))
  for where, ln in lines:
    ln = re.sub(r"\s{2,}[#(].*$", "", ln.split("  #")[0]).replace("[--resume]", "--resume")
    for part in ln.split("&&"):
      words = shlex.split(part)
      if words[:1] == ["mpipjax"]:
        found.append((where, words[1:]))
  return found


COMMANDS = _commands()


def test_the_documented_commands_are_found():
  names = {argv[0] for _, argv in COMMANDS}
  assert {"simulate", "train", "export", "evaluate", "sweep", "reproduce", "bench"} <= names
  assert any(w == "README.md" for w, _ in COMMANDS) and any(w == "sweep.toml" for w, _ in COMMANDS)


@pytest.mark.parametrize("where, argv", COMMANDS, ids=[f"{w}: {' '.join(a)}" for w, a in COMMANDS])
def test_documented_command_parses_and_resolves(where, argv, monkeypatch):
  monkeypatch.chdir(ROOT)
  args = cli.build_parser().parse_args(argv)
  if args.command == "bench":  # a registered benchmark, and its script
    assert args.name in bench.BENCHMARKS, (args.name, bench.names())
    assert os.path.isfile(os.path.join(ROOT, "experiments", f"bench_{args.name}.py"))
    return
  if args.config:
    assert os.path.isfile(args.config), args.config
  cfg = (
    table1.load_config(None, args.set)
    if args.command == "reproduce" and args.config is None
    else config.load(args.config, args.set)
  )
  if args.command == "reproduce":
    table1.check_config(cfg)
  if args.command == "sweep" or (args.command == "train" and cfg.demos.source == "file"):
    # the demonstrations file a sweep reads is what an earlier documented command writes
    assert cfg.demos.source == "file"
    written = [
      config.load(a.config).run_dir
      for a in (cli.build_parser().parse_args(v) for _, v in COMMANDS)
      if a.command in ("simulate", "reproduce") and a.config
    ]
    assert os.path.dirname(cfg.demos.path) in written, (cfg.demos.path, written)


def test_the_readmes_command_line_chain_runs_end_to_end(tmp_path, monkeypatch, capsys):
  """The README's simulate -> train -> export -> evaluate chain (configs/sim_small.toml) runs as
  written, with tiny overrides: the walker's demonstrations, the IP, the exported file, and the
  exported file walking the closed loop against passive (the commands share one config)."""
  import jax

  chain = [
    argv
    for where, argv in COMMANDS
    if where == "README.md"
    and argv[0] in ("simulate", "train", "export", "evaluate")
    and "configs/sim_small.toml" in argv
    and "--out" not in argv
  ]
  assert [a[0] for a in chain] == ["simulate", "train", "export", "evaluate"]
  tiny = [
    f"out_dir={tmp_path}",
    "demos.walkers=2",
    "demos.duration=6.0",
    "eval.walkers=1",
    "eval.duration=3.0",
    "mpc.iterations=5",
  ]
  monkeypatch.chdir(ROOT)
  before = jax.config.jax_enable_x64
  try:
    for argv in chain:
      assert cli.main(argv + [w for s in tiny for w in ("--set", s)]) == 0, argv
  finally:
    jax.config.update("jax_enable_x64", before)
  run = tmp_path / "sim_small"
  for name in ("demos.npz", "checkpoint", "controller.npz", "evaluation/evaluation.json"):
    assert (run / name).exists(), name
  out = capsys.readouterr().out
  assert "the exported NumPy runtime" in out and "vs passive per stride" in out
