"""Sweep: traced settings vmapped, shape groups looped, resume skips finished groups."""

import csv
import dataclasses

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


def test_vmapped_settings_equal_one_at_a_time_and_batches_equal_one_batch(tmp_path, capsys):
  cfg = _cfg(tmp_path, control_every=[1])
  demos = sweep._load_demos(cfg)
  group = sweep.shape_groups(cfg)[0]
  traced = sweep.traced_grid(cfg)
  both, _ = sweep.evaluate_group(cfg, demos, group, traced)
  assert "in 1 batch(es)" in capsys.readouterr().err  # the memory plan, printed
  # one setting alone, in batches of 3 (setting, held-out stride) pairs (the last one padded)
  small = dataclasses.replace(cfg, sweep=dataclasses.replace(cfg.sweep, batch_size=3))
  single, _ = sweep.evaluate_group(small, demos, group, traced[1:])
  n_test = round(cfg.sweep.holdout * cfg.demos.n_demos)
  assert f"{n_test} (setting, held-out stride) pairs in {-(-n_test // 3)} batch(es) of 3" in (
    capsys.readouterr().err
  )
  np.testing.assert_allclose(both[1], single[0], rtol=1e-4, atol=1e-6)


def test_batch_plan_fits_the_budget():
  linear = lambda c: 1000.0 + 100.0 * c  # bytes per device of a batch of c
  calls = []
  counted = lambda c: (calls.append(c), linear(c))[1]
  assert sweep.plan_batches(100, 1, 1e9, counted) == (100, 11000.0)  # all at once
  assert calls == [100]  # one program compiled
  # too big: scaled in proportion (1650 / 11000 x 100 = 15, 2500 B: too much with the fixed part),
  # then along the line through both sizes (1000 + 100 c <= 1650: 6)
  assert sweep.plan_batches(100, 1, 1650.0, linear) == (6, 1600.0)
  assert sweep.plan_batches(7, 4, 1e9, linear)[0] == 8  # a multiple of the device count
  assert sweep.plan_batches(100, 2, 3000.0, linear) == (20, 3000.0)
  # memory off any line: whatever the guesses, the plan fits the budget
  for mem in (
    lambda c: 10.0 * c * c,
    lambda c: 100.0 * c + (0.0 if c < 8 else 5000.0),
    lambda c: 50.0 * c**1.5 + 300.0,
  ):
    size, used = sweep.plan_batches(100, 2, 2000.0, mem)
    assert used == mem(size) <= 2000.0 and size % 2 == 0 and size >= 2
  assert sweep.plan_batches(100, 1, 1.0, lambda c: None) == (100, None)  # memory unknown
  assert sweep.plan_batches(100, 3, 1.0, linear, size=4) == (6, 1600.0)  # a given size
  with pytest.raises(ValueError, match="raise sweep.memory_gb or lower ensemble_size"):
    sweep.plan_batches(100, 1, 500.0, linear)


def test_memory_budget_from_the_config_or_the_free_memory():
  b, where = sweep.memory_budget(2.0)
  assert b == 2e9 and "sweep.memory_gb" in where
  b, where = sweep.memory_budget(0.0)
  assert 0 < b and "60%" in where


def test_bad_sweep_config():
  with pytest.raises(ValueError, match="noise_scale: needs at least one value"):
    config.SweepConfig(noise_scale=())
  with pytest.raises(ValueError, match="signal_horizon"):
    config.SweepConfig(signal_horizon=(1.5,))
  with pytest.raises(ValueError, match="sweep.memory_gb: expected a finite number"):
    config.SweepConfig(memory_gb=float("nan"))
  with pytest.raises(ValueError, match="sweep.batch_size: expected an integer >= 0"):
    config.SweepConfig(batch_size=-1)
