"""A short run of the paper's simulation experiment end to end on CPU (real walker, real MPC)."""

import json
import os

import numpy as np
import pytest

from mpipjax import table1


@pytest.fixture(scope="module")
def result(tmp_path_factory):
  out = tmp_path_factory.mktemp("table1")
  cfg = table1.load_config(None, [
      f"out_dir={out}", "threads=2",
      'controllers=["passive","quasi_passive","reactive_ip","mpip_knee"]',
      "demos.walkers=2", "demos.duration=7.0", "eval.walkers=2", "eval.duration=5.0",
      "eval.prosthesis_every=4", "mpc.n_candidates=4", "mpc.iterations=10", "ip.n_basis=8"])
  return cfg, table1.run(cfg), out


def test_table_files_and_rows(result):
  cfg, summary, out = result
  for name in ("table1.md", "table1.csv", "summary.json", "config.json", "demos.npz",
               "fig5_knee_force.png", "fig4_mpc_candidates.png"):
    assert os.path.getsize(out / name) > 0, name
  rows = {r["controller"]: r for r in summary["rows"]}
  assert set(rows) == {"passive", "quasi_passive", "reactive_ip", "mpip_knee"}
  for name, r in rows.items():
    assert r["strides"] >= 1, name
    s = r["knee_cost_impulse"]
    assert np.isfinite(s["mean"]) and s["mean"] > 0  # a knee carries load every stride
  # Paired differences exist against passive only, never for passive itself.
  assert rows["passive"]["knee_cost_impulse"]["difference"] is None
  assert rows["mpip_knee"]["knee_cost_impulse"]["difference"]["n"] >= 1
  # A planar model never reports a medial knee impulse.
  assert rows["passive"]["medial_knee_impulse_r"]["available"] is False
  md = (out / "table1.md").read_text()
  assert "n/a" in md and "mpip_knee" in md
  # MPIP is paired against both second baselines too, on the same strides.
  for second in ("reactive_ip", "quasi_passive"):
    d = summary[f"vs_{second}"]["mpip_knee"]["difference"]
    assert d["n"] == rows["mpip_knee"]["knee_cost_impulse"]["difference"]["n"]
    assert np.isfinite(d["mean"]) and d["ci_low"] <= d["mean"] <= d["ci_high"]
  assert "Paired against quasi-passive" in md
  # The quasi-passive prosthesis follows its push-off curve: a negative stride-mean offset
  # within [-A, 0] (A = demos.quasi_passive), the passive one holds 0.
  qp = rows["quasi_passive"]["offset_command"]["mean"]
  assert -cfg.demos.quasi_passive <= qp < -0.005
  assert rows["passive"]["offset_command"]["mean"] == pytest.approx(0.0, abs=1e-9)
  resolved = json.loads((out / "config.json").read_text())
  assert resolved["eval"]["walkers"] == 2 and resolved["mpc"]["iterations"] == 10


def test_forecasts_logged_for_filter_controllers(result):
  _, summary, _ = result
  rows = {r["controller"]: r for r in summary["rows"]}
  assert rows["passive"]["forecast_nrmse"] is None
  f = rows["reactive_ip"]["forecast_nrmse"]
  assert set(f) == {"knee_contact_vertical_r", "knee_contact_vertical_l", "muscle_groups_r"}


def test_bad_table_config():
  with pytest.raises(ValueError, match="controllers: unknown"):
    table1.Table1Config(controllers=("passive", "pid"))
  with pytest.raises(ValueError, match="baseline"):
    table1.Table1Config(controllers=("mpip_knee",))
