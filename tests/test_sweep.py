"""Sweep: traced settings vmapped, shape groups looped, resume skips finished groups."""

import csv

import numpy as np
import pytest

from mpipjax import config
from mpipjax.paper import sweep


def _cfg(tmp_path, out_dir=None, **kw):
  sweep_values = dict(
    n_basis=[6], control_every=[1, 2], noise_scale=[0.5, 2.0], signal_horizon=[0.2]
  )
  sweep_values.update(kw)
  return config.load(
    None,
    [
      f"out_dir={tmp_path if out_dir is None else out_dir}",
      "name=sw",
      "demos.n_demos=40",
      "filter.initial_phase_std=0.05",
      "mpc.n_candidates=2",
      "mpc.iterations=5",
      "mpc.cost.prosthesis_ankle=none",
    ]
    + [f"sweep.{k}={v}" for k, v in sweep_values.items()],
  )


def test_sweep_resumes_without_redoing_finished_groups(tmp_path, monkeypatch):
  cfg = _cfg(tmp_path)
  real = sweep.evaluate_group
  calls = []

  def interrupted(c, d, group, traced):
    calls.append(group)
    if len(calls) == 2:
      raise KeyboardInterrupt  # the sweep is killed during the second shape group
    return real(c, d, group, traced)

  monkeypatch.setattr(sweep, "evaluate_group", interrupted)
  with pytest.raises(KeyboardInterrupt):
    sweep.run(cfg, progress=False)
  calls.clear()
  monkeypatch.setattr(sweep, "evaluate_group", lambda *a: (calls.append(a[2]), real(*a))[1])
  path = sweep.run(cfg, progress=False)
  assert calls == [(6, 1.0, 0, 2)]  # only the unfinished group ran
  rows = list(csv.DictReader(open(path)))
  metrics = sweep.metric_names(["knee_force", "muscle_force"])
  assert len(rows) == 2 * 2 * len(metrics)  # 2 shape groups x 2 traced settings x metrics
  vals = {(r["control_every"], r["noise_scale"], r["metric"]): float(r["value"]) for r in rows}
  assert all(np.isfinite(v) for v in vals.values())
  # Sensible numbers: the phase is tracked and the latent forecast beats the channel's spread.
  assert vals[("1", "0.5", "phase_error")] < 0.05
  assert vals[("1", "0.5", "nrmse_knee_force_0.2")] < 0.5
  # The same sweep reached by another spelling of out_dir resumes: nothing is left to run.
  monkeypatch.chdir(tmp_path)
  calls.clear()
  for spelling in (".", f"{tmp_path}/./", "../" + tmp_path.name):
    sweep.run(_cfg(tmp_path, out_dir=spelling), progress=False)
  assert calls == []
  # A different config in the same directory is refused, not silently mixed.
  with pytest.raises(ValueError, match="different sweep config"):
    sweep.run(_cfg(tmp_path, noise_scale=[1.0, 3.0]), progress=False)


def test_vmapped_settings_equal_one_at_a_time(tmp_path):
  cfg = _cfg(tmp_path, control_every=[1])
  demos = sweep._load_demos(cfg)
  group = sweep.shape_groups(cfg)[0]
  traced = sweep.traced_grid(cfg)
  both, _ = sweep.evaluate_group(cfg, demos, group, traced)
  single, _ = sweep.evaluate_group(cfg, demos, group, traced[1:])
  np.testing.assert_allclose(both[1], single[0], rtol=1e-4, atol=1e-6)


def test_bad_sweep_config():
  with pytest.raises(ValueError, match="noise_scale: needs at least one value"):
    config.SweepConfig(noise_scale=())
  with pytest.raises(ValueError, match="signal_horizon"):
    config.SweepConfig(signal_horizon=(1.5,))
