"""Table 1's part files: what their fingerprints identify (content, not how it was reached)."""

import os

import numpy as np

from mpipjax import cli, config
from mpipjax.data import Demonstrations
from mpipjax.eval import store

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(ROOT, "configs", "tiny.toml")


def test_given_demos_equal_to_the_runs_own_have_the_runs_ip_fingerprint(tmp_path, monkeypatch):
  cfg = config.load(TINY, [f"out_dir={tmp_path}"])
  simulated = store.ip_fingerprint(cfg)
  assert cli.main(["simulate", "--synthetic", "-c", TINY, "--set", f"out_dir={tmp_path}"]) == 0
  own = os.path.join(cfg.run_dir, "demos.npz")
  demos = Demonstrations.load_npz(own)
  assert store.ip_fingerprint(cfg, demos) == simulated  # `reproduce --resume --demos <own>`
  # however the run folder is spelled
  monkeypatch.chdir(tmp_path)
  assert store.ip_fingerprint(config.load(TINY, ["out_dir=."]), demos) == simulated
  # other demonstrations are given ones, named by their content
  other = [a.copy() for a in demos.trajectories]
  other[0][0, 0] += 1.0
  changed = Demonstrations(demos.schema, tuple(other), demos.sample_rate)
  assert store.ip_fingerprint(cfg, changed) not in (simulated, store.ip_fingerprint(cfg, demos))
  assert store.ip_fingerprint(cfg, changed) == store.ip_fingerprint(cfg, changed)
  # the run's demos.npz simulated with other [demos] settings is not this run's own
  other_cfg = config.load(TINY, [f"out_dir={tmp_path}", "demos.noise=0.02"])
  assert store.ip_fingerprint(other_cfg, demos) != store.ip_fingerprint(other_cfg)
  np.testing.assert_array_equal(demos.trajectories[0], Demonstrations.load_npz(own).trajectories[0])
