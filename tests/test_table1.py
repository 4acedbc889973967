"""A short run of the paper's simulation experiment end to end on CPU (real walker, real MPC)."""

import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax import config
from mpipjax.eval import best_curve, closed_loop, report
from mpipjax.eval import results as results_lib
from mpipjax.paper import table1


@pytest.fixture(scope="module")
def result(tmp_path_factory):
  out = tmp_path_factory.mktemp("table1")
  cfg = table1.load_config(
    None,
    [
      f"out_dir={out.parent}",
      f"name={out.name}",
      "threads=2",
      'eval.controllers=["passive","quasi_passive","reactive_ip","best_fixed_knee","mpip_knee"]',
      "yardstick.walkers=2",
      "yardstick.duration=4.0",
      "yardstick.population=2",
      "yardstick.generations=1",
      "yardstick.identify_directions=1",
      "demos.walkers=2",
      "demos.duration=7.0",
      "eval.walkers=2",
      "eval.duration=5.0",
      "eval.prosthesis_every=4",
      "mpc.n_candidates=4",
      "mpc.iterations=10",
      "ip.fit.basis.n_basis=8",
    ],
  )
  return cfg, table1.run(cfg), out


def test_table_files_and_rows(result):
  cfg, summary, out = result
  for name in (
    "table1.md",
    "table1.csv",
    "summary.json",
    "config.json",
    "demos.npz",
    "fig5_knee_force.png",
    "fig4_mpc_candidates.png",
    "fig_forest.png",
    "headline.json",
  ):
    assert os.path.getsize(out / name) > 0, name
  rows = {r["controller"]: r for r in summary["rows"]}
  assert set(rows) == {"passive", "quasi_passive", "reactive_ip", "best_fixed_knee", "mpip_knee"}
  # The best fixed curve was searched on the training walkers (1 start + 2 candidates) and
  # walked the evaluation walkers as a row.
  found = json.loads((out / "parts" / "best_fixed_knee.json").read_text())
  assert found["evaluations"] == 3 and found["cost"] == "knee" and len(found["curve"]) == 101
  assert found["settings"]["seed"] != cfg.eval.seed and np.isfinite(found["training_percent"])
  assert rows["best_fixed_knee"]["strides"] >= 1
  # The identification table: the top principal direction and the best curve's direction.
  ident = json.loads((out / "identification.json").read_text())
  assert [r["direction"] for r in ident["rows"]] == ["pc1", "best_fixed_knee"]
  for r in ident["rows"]:
    e = r["channels"]["knee_contact_vertical_r"]
    assert np.isfinite(e["predicted"]) and e["measured"]["walkers"] + e["measured"]["dropped"] == 2
  assert "| pc1 |" in (out / "identification.md").read_text()
  # MPIP knee's predicted against realised cost change, regressed over its ticks and plotted.
  cal = summary["calibration"]["mpip_knee"]
  assert cal["n"] > 10 and cal["n_clusters"] == 2 and np.isfinite(cal["slope"])
  assert os.path.getsize(out / "fig_calibration_mpip_knee.png") > 0
  for name, r in rows.items():
    assert r["strides"] >= 1, name
    s = r["knee_cost_impulse"]
    assert np.isfinite(s["mean"]) and s["mean"] > 0  # a knee carries load every stride
  # Paired differences exist against passive only, never for passive itself.
  assert rows["passive"]["knee_cost_impulse"]["difference"] is None
  assert rows["mpip_knee"]["knee_cost_impulse"]["difference"]["n"] >= 1
  # A planar model never reports a medial knee impulse.
  assert rows["passive"]["medial_knee_impulse_r"]["available"] is False
  # 5-s walks have fewer counted strides than the exponent asks: n/a with the reason, no NaN
  assert rows["passive"]["lds"]["available"] is False
  assert "eval.lds_strides" in rows["passive"]["lds"]["note"]
  lines = [l for l in (out / "table1.md").read_text().splitlines() if l.startswith("| passive ")]
  assert lines and lines[0].endswith("| n/a |")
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
  assert set(f) == {
    "knee_contact_vertical_r",
    "knee_contact_vertical_l",
    "muscle_groups_r",
    "ankle_angle_l",
  }


def test_bad_table_config():
  with pytest.raises(ValueError, match="eval.controllers: unknown"):
    table1.load_config(None, ['eval.controllers=["passive", "pid"]'])
  with pytest.raises(ValueError, match="baseline"):
    table1.load_config(None, ['eval.controllers=["mpip_knee"]'])
  with pytest.raises(ValueError, match=r"names: unknown controllers \['pid'\]"):
    table1.build_controllers(None, table1.default_config(), 25.0, names=["passive", "pid"])
  with pytest.raises(ValueError, match=r"eval.lds_strides: .* needs >= 2 strides"):
    table1.check_config(table1.load_config(None, ["eval.lds_strides=1"]))
  with pytest.raises(ValueError, match="demos.source: Table 1 needs 'walker'"):
    table1.check_config(table1.load_config(None, ["demos.source=synthetic"]))
  with pytest.raises(ValueError, match="mpc.cost.knee_channels: 'nope' is not among ip.channels"):
    table1.check_config(table1.load_config(None, ['mpc.cost.knee_channels=["nope"]']))
  # the medial-knee rows need a 3D walker; the planar default's IP has no adduction moment
  assert not set(table1.THREE_D_ROWS) & set(table1.default_config().eval.controllers)
  for row, source in (("mpip_medial_knee", "walker"), ("best_fixed_medial_knee", "file")):
    with pytest.raises(ValueError, match=rf"\['{row}'\] need a 3D walker .* tuned on 'amputee'"):
      table1.check_config(
        table1.load_config(
          None,
          [f'eval.controllers=["passive", "{row}"]', f"demos.source={source}", "demos.path=d.npz"],
        )
      )
  with pytest.raises(ValueError, match=r"cost: 'medial_knee' needs a 3D walker .* 'amputee'"):
    best_curve.Objective(table1.default_config(), "medial_knee")  # before any walk


def test_table1_sim_toml_is_the_default_config():
  path = os.path.join(os.path.dirname(os.path.dirname(__file__)), "configs", "table1_sim.toml")
  assert config.load(path) == table1.default_config()


# ---- resuming from the per-controller parts ----------------------------------------------------


def _rows(summary):
  return json.dumps(summary["rows"], sort_keys=True, default=float)


def test_resume_reuses_every_part(result, monkeypatch):
  cfg, summary, out = result
  for name in ("ip", *cfg.eval.controllers):
    assert os.path.getsize(out / "parts" / f"{name}.npz") > 0, name

  def refuse(*a, **k):
    raise AssertionError("a resumed run with every part present must not simulate")

  monkeypatch.setattr(closed_loop, "run", refuse)
  monkeypatch.setattr(table1, "fit", refuse)
  from mpipjax.sim import demos as demos_lib

  monkeypatch.setattr(demos_lib, "simulate", refuse)
  again = table1.run(cfg, resume=True)
  assert _rows(again) == _rows(summary)
  # not only their JSON: the forecast tables keep their float keys through the files
  assert [r["forecast_nrmse"] for r in again["rows"]] == [
    r["forecast_nrmse"] for r in summary["rows"]
  ]
  for second in report.SECOND_BASELINES:
    assert again[f"vs_{second}"] == summary[f"vs_{second}"]


def test_resume_walks_only_the_missing_controller(result, monkeypatch, tmp_path):
  cfg, summary, out = result
  shutil.copytree(out / "parts", tmp_path / "parts")
  os.remove(tmp_path / "parts" / "quasi_passive.npz")
  walked, real = [], closed_loop.run
  monkeypatch.setattr(
    closed_loop, "run", lambda name, *a, **k: walked.append(name) or real(name, *a, **k)
  )
  again = table1.run(
    dataclasses.replace(cfg, out_dir=str(tmp_path.parent), name=tmp_path.name), resume=True
  )
  assert walked == ["quasi_passive"]
  assert (tmp_path / "parts" / "quasi_passive.npz").exists()
  # the same walkers from the same starts: the recomputed row equals the first run's
  assert _rows(again) == _rows(summary)


def test_resume_refuses_parts_of_another_config(result, tmp_path):
  cfg, _, out = result
  shutil.copytree(out / "parts", tmp_path / "parts")
  other = dataclasses.replace(
    cfg,
    out_dir=str(tmp_path.parent),
    name=tmp_path.name,
    eval=dataclasses.replace(cfg.eval, seed=cfg.eval.seed + 1),
  )
  with pytest.raises(ValueError, match="passive.npz: made with another configuration"):
    table1.run(other, resume=True)
  # the IP is fingerprinted by the demonstrations and the fit settings
  other = dataclasses.replace(
    cfg,
    out_dir=str(tmp_path.parent),
    name=tmp_path.name,
    ip=dataclasses.replace(cfg.ip, fit=dataclasses.replace(cfg.ip.fit, shrinkage=1e-3)),
  )
  with pytest.raises(ValueError, match="ip.npz: made with another configuration"):
    table1.run(other, resume=True)


def test_mpc_ablation_reuses_the_baselines_parts(result, tmp_path):
  cfg, _, out = result
  from mpipjax.eval import store

  model, _ = store.load_ip(str(out / "parts" / "ip.npz"), store.ip_fingerprint(cfg))
  ablation = dataclasses.replace(
    cfg,
    out_dir=str(tmp_path.parent),
    name=tmp_path.name,
    mpc=dataclasses.replace(
      cfg.mpc,
      cost=dataclasses.replace(cfg.mpc.cost, weights=config.CostWeights(control_change=0.0)),
    ),
  )
  knee = dataclasses.replace(
    cfg,
    mpc=dataclasses.replace(
      cfg.mpc,
      cost=dataclasses.replace(cfg.mpc.cost, knee_channels=("knee_contact_vertical_l",)),
    ),
  )
  for name in cfg.eval.controllers:
    fp = store.result_fingerprint(cfg, model, name)
    same = store.result_fingerprint(ablation, model, name) == fp
    assert same == (name in store.MPC_FREE), name
    # the knee channel names the knee-cost column of every row
    assert store.result_fingerprint(knee, model, name) != fp
  # resumed from a copy of the table's parts: the baselines (walked first) load, and the first
  # part refused is the MPIP one
  shutil.copytree(out / "parts", tmp_path / "parts")
  with pytest.raises(ValueError, match="mpip_knee.npz: made with another configuration"):
    table1.run(ablation, resume=True)


def test_part_files_roundtrip_and_bad_files(result, tmp_path):
  cfg, _, out = result
  from mpipjax.eval import store

  model, correlation = store.load_ip(str(out / "parts" / "ip.npz"), store.ip_fingerprint(cfg))
  fp = store.result_fingerprint(cfg, model, "mpip_knee")
  res = store.load_result(str(out / "parts" / "mpip_knee.npz"), fp)
  assert res.name == "mpip_knee" and res.metrics.medial_knee_impulse_r is None
  assert res.fig4_observations is not None and res.forecast is not None
  assert res.metrics.valid.shape == (cfg.eval.walkers, 64)  # padded back to the stride slots
  with np.load(out / "parts" / "mpip_knee.npz") as z:  # stored up to the last slot in use
    used = z["metrics/valid"].shape[1]
  assert used < 64 and res.metrics.valid[:, used:].sum() == 0
  assert all(isinstance(k, float) for d in res.forecast.values() for k in d)
  store.save_result(str(tmp_path / "copy.npz"), res, fp)
  back = store.load_result(str(tmp_path / "copy.npz"), fp)
  for a, b in zip(jax.tree.leaves(res), jax.tree.leaves(back)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert back.forecast == res.forecast and back.body_mass == res.body_mass
  with pytest.raises(ValueError, match="holds a 'controller result', expected a 'ip'"):
    store.load_ip(str(tmp_path / "copy.npz"), fp)
  np.savez(
    tmp_path / "old.npz", format=np.asarray(99), kind=np.asarray("ip"), fingerprint=np.asarray(fp)
  )
  with pytest.raises(ValueError, match="file format 99"):
    store.load_ip(str(tmp_path / "old.npz"), fp)
  np.savez(tmp_path / "foreign.npz", x=np.zeros(3))
  with pytest.raises(ValueError, match="not an mpipjax Table 1 ip file"):
    store.load_ip(str(tmp_path / "foreign.npz"), fp)
  with pytest.raises(FileNotFoundError, match="no such controller result file"):
    store.load_result(str(tmp_path / "missing.npz"), fp)


def _tiny_result():
  from mpipjax.biomech.metrics import StrideMetrics
  from mpipjax.eval import store

  rng = np.random.default_rng(0)
  fields = {
    f: None if f in store.OPTIONAL_METRICS else rng.random((2, 5)) for f in StrideMetrics._fields
  }
  fields["valid"] = fields["steps_found"] = np.array([[True] * 3 + [False] * 2] * 2)
  return store.ControllerResult(
    name="passive",
    metrics=StrideMetrics(**fields),
    extra={k: rng.random((2, 5)) for k in store.EXTRA_FIELDS},
    fell=np.array([False, True]),
    lds=np.array([0.5, np.nan]),
    forecast={"knee_contact_vertical_r": {0.1: 0.5, 0.2: None}},
    knee_curve=rng.random((2, 11)),
    knee_strides=6,
    fig4_observations=None,
    body_mass=80.0,
  )


def _without(src, dst, key=None, meta_key=None):
  """A copy of the part file `src` at `dst` lacking the entry `key` or the meta entry."""
  with np.load(src) as z:
    data = {k: z[k] for k in z.files if k != key}
  if meta_key is not None:
    meta = json.loads(str(data["meta"]))
    del meta[meta_key]
    data["meta"] = np.asarray(json.dumps(meta))
  np.savez(dst, **data)
  return str(dst)


def test_a_part_lacking_a_field_is_refused_by_name(tmp_path):
  """No field of a stored result is filled in: a file without one is refused, naming the file
  and the field, but for the metrics a model does not define (the planar medial impulses) and
  Fig. 4's observations (MPIP knee only)."""
  from mpipjax.eval import store

  res, fp = _tiny_result(), "f" * 64
  path = str(tmp_path / "passive.npz")
  store.save_result(path, res, fp)
  back = store.load_result(path, fp)
  assert back.metrics.medial_knee_impulse_r is None and back.fig4_observations is None
  assert back.metrics.valid.shape == (2, 5) and set(back.extra) == set(store.EXTRA_FIELDS)
  with np.load(path) as z:
    assert "metrics/medial_knee_impulse_r" not in z.files and "fig4_observations" not in z.files
  for key in ("metrics/walking_speed", "extra/offset_command", "lds", "knee_curve", "meta"):
    bad = _without(path, tmp_path / "bad.npz", key=key)
    with pytest.raises(ValueError, match=rf"bad.npz: no '{key}' field .*rebuild it"):
      store.load_result(bad, fp)
  for key in ("body_mass", "stride_slots", "forecast"):
    bad = _without(path, tmp_path / "bad.npz", meta_key=key)
    with pytest.raises(ValueError, match=rf"bad.npz: no 'meta/{key}' field .*rebuild it"):
      store.load_result(bad, fp)


def test_lyapunov_batched_equals_per_walker_reference():
  """The jitted, walker-mapped exponent equals stability.stride_lyapunov walker by walker;
  a walker with fewer counted strides than asked is left out (NaN)."""
  from mpipjax.biomech import stability
  from mpipjax.biomech.metrics import StrideWindows

  rng = np.random.default_rng(0)
  per, n_str, slots, k = 100, 14, 16, 10
  t = np.arange(per * n_str + 1) / per
  names = ("other",) + results_lib.LDS_CHANNELS[::-1]  # the state is picked by name, not position
  values = np.stack(
    [
      np.stack(
        [
          np.sin(2 * np.pi * (t + 0.1 * j)) + 0.05 * rng.standard_normal(t.size)
          for j in range(len(names))
        ],
        1,
      )
      for _ in range(2)
    ]
  )
  start = np.zeros((2, slots), np.int32)
  stop = np.zeros((2, slots), np.int32)
  valid = np.zeros((2, slots), bool)
  start[:, :n_str] = np.arange(n_str) * per
  stop[:, :n_str] = start[:, :n_str] + per
  valid[0, :n_str] = True
  valid[1, : k - 2] = True  # too few
  strides = StrideWindows(start, stop, valid)
  got = results_lib.lyapunov(values, names, strides, k)
  ref = stability.stride_lyapunov(
    jnp.asarray(values[0][:, [names.index(c) for c in results_lib.LDS_CHANNELS]]),
    StrideWindows(*(jnp.asarray(x[0]) for x in strides)),
    stability.LyapunovConfig(),
    k,
  )
  assert bool(ref.ok)
  # float32: jit and eager may pick a different nearest neighbour now and then (~1e-4 here)
  np.testing.assert_allclose(got[0], float(ref.exponent), rtol=5e-3)
  assert np.isnan(got[1])
  # more strides than there are stride slots: every walker left out (no compile needed)
  assert np.isnan(results_lib.lyapunov(values, names, strides, slots + 1)).all()


def test_walkers_walk_different_cost_weights_in_one_closed_loop_run(result):
  # Three copies of one walker: the knee cost, the knee cost again, the muscle cost (one program).
  cfg, _, out = result
  from mpipjax.eval import closed_loop, store

  model, _ = store.load_ip(str(out / "parts" / "ip.npz"), store.ip_fingerprint(cfg))
  cl_cfg = closed_loop.ClosedLoopConfig(
    walkers=1, duration=1.2, prosthesis_every=4, threads=2, seed=cfg.eval.seed
  )
  walkers = closed_loop.make_walkers(cl_cfg)
  rate = 1.0 / (walkers.control_dt * cl_cfg.prosthesis_every)
  ctrl = table1.build_controllers(model, cfg, rate, names=["mpip_knee"])["mpip_knee"]
  knee = table1.mpc_setup(model, cfg, "mpip_knee")[1]
  muscle = table1.mpc_setup(model, cfg, "mpip_muscle")[1]
  three = closed_loop.tile_walkers(walkers, 3)
  np.testing.assert_array_equal(three.states[2], walkers.states[0])
  stacked = jax.tree.map(lambda *x: jnp.stack(x), knee, knee, muscle)
  r = closed_loop.run("mpip", ctrl, three, cl_cfg, model=model, mpc_params=stacked, progress=False)
  own = closed_loop.run("mpip", ctrl, three, cl_cfg, model=model, progress=False)  # all knee
  assert not r.fell.any()
  # the copies share starts and filter draws: with the same numbers they walk alike
  np.testing.assert_allclose(own.commands[1:], own.commands[:2], atol=1e-6)
  # the copies given the controller's own numbers walk as without mpc_params; the muscle copy
  # commands otherwise
  np.testing.assert_allclose(r.commands[:2], own.commands[:2], atol=1e-6)
  np.testing.assert_allclose(r.values[:2], own.values[:2], atol=1e-6)
  assert np.max(np.abs(r.commands[2] - own.commands[2])) > 1e-3
  with pytest.raises(ValueError, match=r"params.cost_weights: expected shape \(3, "):
    closed_loop.run("mpip", ctrl, three, cl_cfg, model=model, mpc_params=knee, progress=False)
  passive = table1.build_controllers(model, cfg, rate, names=["passive"])["passive"]
  with pytest.raises(ValueError, match="mpc_params: controller 'passive' is not an mpip"):
    closed_loop.run(
      "passive", passive, three, cl_cfg, model=model, mpc_params=stacked, progress=False
    )
  with pytest.raises(ValueError, match="k: expected a positive number of copies"):
    closed_loop.tile_walkers(walkers, 0)


def test_exported_controller_walks_the_table_walkers(result, tmp_path):
  """`mpipjax evaluate --controller F` in closed loop: the exported NumPy runtime (one per walker)
  walks Table 1's evaluation walkers; its passive baseline is Table 1's passive row (the same
  walkers, the same engine); exported from the table's MPIP knee, it reports that row's paired
  changes; commands stay finite and within the file's bounds; a controller of another rate is
  refused before walking."""
  from mpipjax import cli
  from mpipjax.eval import device_loop, store
  from mpipjax.export.runtime import DeviceController

  cfg, summary, out = result
  model, _ = store.load_ip(str(out / "parts" / "ip.npz"), store.ip_fingerprint(cfg))
  # the table's own MPC (FISTA, the Mahalanobis term) and filter; the runtime's predict is
  # deterministic (the table's phase process noise is 1e-9)
  ecfg = dataclasses.replace(
    cfg,
    export=dataclasses.replace(cfg.export, control_rate=25.0),  # 100 Hz / prosthesis_every 4
    filter=dataclasses.replace(cfg.filter, phase_process_noise=0.0),
  )
  path = str(tmp_path / "controller.npz")
  cli.build_controller(ecfg, model).save(path)
  got = device_loop.evaluate(ecfg, path, str(tmp_path / "evaluation"), progress=False)
  table = {r["controller"]: r for r in summary["rows"]}
  # The file is Table 1's MPIP knee: its walks report that row's metrics. Not bit for bit (the
  # table's controller runs in float32 JAX, the runtime in float64 NumPy, and the walks part
  # over seconds), but the same paired changes against passive within their walker-level CIs
  # and within half the walkers' spread (measured at the table's Mahalanobis weight 3: knee
  # +2.99% against the row's +3.75%, muscles +4.79% against +5.47%, prosthetic torque impulse,
  # whose baseline is small, +13.9% against +17.1%, i.e. 0.53 N·m·s with walker sd 0.8-1.6;
  # at weight 0.3 knee +4.05 / +3.83%, muscles +5.35 / +4.73%).
  assert got["strides"]["exported"] == table["mpip_knee"]["strides"]
  for key in ("knee_cost_impulse", "muscle_impulse_r", "prosthetic_torque_impulse"):
    a = got["paired_vs_passive"][key]["per_stride"]
    b = table["mpip_knee"]["paired"]["passive"][key]["per_stride"]
    assert a["n"] == b["n"] == cfg.eval.walkers and a["baseline_mean"] == b["baseline_mean"]
    assert b["ci_low"] <= a["mean"] <= b["ci_high"] and a["ci_low"] <= b["mean"] <= a["ci_high"]
    assert abs(a["mean"] - b["mean"]) < 0.5 * max(a["sd"], b["sd"]), (key, a, b)
    if key != "prosthetic_torque_impulse":  # the cost channels: within 1.5 pp too
      assert abs(a["percent"] - b["percent"]) < 1.5, (key, a["percent"], b["percent"])
  assert got["strides"]["passive"] == table["passive"]["strides"]
  assert got["falls"]["passive"] == table["passive"]["falls"]
  assert got["strides"]["exported"] >= 1
  lo, hi = got["commands"]["bounds"]
  assert lo <= got["commands"]["min"] <= got["commands"]["max"] <= hi
  assert got["counters"]["steps"] == cfg.eval.walkers * int(cfg.eval.duration * 25)
  knee = got["paired_vs_passive"]["knee_cost_impulse"]["per_stride"]
  assert knee["n"] == cfg.eval.walkers and np.isfinite(knee["percent"])
  latent = {c for c, g in zip(model.layout.names, model.layout.groups) if g == "latent"}
  assert set(got["estimate_nrmse"]) == latent and "knee_contact_vertical_r" in latent
  assert all(np.isfinite(v) and v > 0 for v in got["estimate_nrmse"].values())
  assert os.path.getsize(got["table"]) > 0
  # the passive row's knee impulses are Table 1's, stride for stride
  rows = open(got["table"]).read()
  assert "exported" in rows and "passive" in rows
  slow = dataclasses.replace(ecfg, export=dataclasses.replace(ecfg.export, control_rate=50.0))
  other = str(tmp_path / "c50.npz")
  cli.build_controller(slow, model).save(other)
  with pytest.raises(ValueError, match="exported for a 50 Hz control rate"):
    device_loop.evaluate(ecfg, other, str(tmp_path / "e2"), progress=False)
  assert DeviceController.load(other).control_rate == 50.0


def test_host_prosthesis_sees_the_recorded_sensors_and_sets_the_offset():
  """A NumPy controller in the MuJoCo engine (``HostProsthesis``) receives every walker's
  observed channels as the run records them, and a constant command walks exactly as the
  constant offsets do."""
  from mpipjax.sim.prosthesis import HostProsthesis

  cl = closed_loop.ClosedLoopConfig(walkers=2, duration=1.0, prosthesis_every=2, seed=100)
  walkers = closed_loop.make_walkers(cl)
  seen = []

  def step(observed):
    seen.append(observed.copy())
    return np.full(observed.shape[0], -0.03)

  run = closed_loop.run_host("host", HostProsthesis(step, 2), walkers, cl, progress=False)
  engine = closed_loop.engine_for(walkers, cl)
  ref = engine.run(walkers.params, walkers.states, prosthesis=np.full(2, -0.03), channels=True)
  np.testing.assert_array_equal(run.values, np.asarray(ref.channels, np.float64))
  names = list(run.channels)
  cols = [names.index(c[0]) for c in device_loop_sensor_channels()]
  assert len(seen) == int(1.0 / walkers.control_dt) // 2
  for j in range(1, len(seen)):  # tick j reads the state after control step 2 j - 1
    np.testing.assert_allclose(seen[j], run.values[:, 2 * j - 1, cols], rtol=1e-6, atol=1e-6)
  with pytest.raises(ValueError, match="one per walker"):
    closed_loop.run_host("bad", HostProsthesis(lambda o: np.zeros(3)), walkers, cl, progress=False)


def device_loop_sensor_channels():
  from mpipjax.sim import sensors

  return sensors.OBSERVED


def test_training_walkers_walk_a_set_of_curves_once(result):
  # the searches and the identification of a run share one TrainingWalkers: a set measured
  # before (the quasi-passive reference) returns the first walk's numbers, as copies; a walk
  # is deterministic (a fresh object walks the same numbers)
  cfg, _, _ = result
  tw = best_curve.TrainingWalkers(cfg)
  qp = best_curve.curve(best_curve.quasi_passive_shape(cfg.demos.quasi_passive), tw.bounds)
  first = tw.measure(qp[None])
  first["knee"]["stride"][:] = -1.0  # the caller's copy
  again = tw.measure(qp[None])
  assert tw.walked == 1
  fresh_walkers = best_curve.TrainingWalkers(cfg)
  fresh_walkers.measure(np.stack([0.5 * qp, -0.5 * qp]))  # another walk first: no history
  fresh = fresh_walkers.measure(qp[None])
  for cost in ("knee", "intact_knee", "muscle"):
    np.testing.assert_array_equal(again[cost]["stride"], fresh[cost]["stride"])
  np.testing.assert_array_equal(again["fell"], fresh["fell"])
  assert np.all(again["knee"]["stride"] > 0)
  tw.measure(np.stack([qp, 0.5 * qp]))
  assert tw.walked == 3
  tw.measure(qp[None], reuse=False)  # walked again when asked (timing)
  assert tw.walked == 4
  with pytest.raises(ValueError, match="another config"):
    best_curve.Objective(dataclasses.replace(cfg, threads=1), "knee", walkers=tw)
