"""Table 1's statistics on synthetic controller results: walker-level paired differences per
stride and per second, the stride-level ones kept, and the fraction of a reduction captured."""

import csv
import dataclasses
import json
import math
import os
import re

import numpy as np
import pytest
from scipy import stats as scipy_stats

from mpipjax import config
from mpipjax.biomech import metrics as metrics_lib
from mpipjax.biomech import stats as st
from mpipjax.eval import headline as headline_lib
from mpipjax.eval import report
from mpipjax.eval.store import ControllerResult

W, S = 7, 9  # walkers, stride slots


def _counts(rng):
  return rng.integers(3, S + 1, W)  # unequal counted strides per walker


def _result(name, walker_level, scale, time_scale, counts, rng, fell=(), three_d=False):
  """A ControllerResult whose impulses are `walker_level * scale` plus stride noise; strides
  last `time_scale` times a walker's base stride time. A walker in `fell` falls after 2
  strides (its later strides are not counted); a walker with count 0 has none."""
  counts = np.array(counts)
  for w in fell:
    counts[w] = min(counts[w], 2)
  valid = np.arange(S)[None, :] < counts[:, None]
  fields = {}
  for f in metrics_lib.StrideMetrics._fields:
    fields[f] = (walker_level[:, None] * scale + rng.normal(0.0, 20.0, (W, S))) * valid
  if not three_d:  # a planar model has no frontal-plane knee moment
    fields["medial_knee_impulse_r"] = fields["medial_knee_impulse_l"] = None
  base_time = 1.0 + 0.05 * np.arange(W)[:, None]
  fields["stride_time"] = base_time * time_scale * rng.uniform(0.97, 1.03, (W, S)) * valid
  fields["valid"] = fields["steps_found"] = valid
  extra = {
    "knee_cost_impulse": (walker_level[:, None] * scale + rng.normal(0.0, 20.0, (W, S))) * valid,
    "knee_contact_impulse_l": (walker_level[:, None] * scale + rng.normal(0.0, 20.0, (W, S)))
    * valid,
    "offset_command": rng.normal(-0.02, 0.005, (W, S)) * valid,
    "ankle_asymmetry": rng.uniform(5.0, 9.0, (W, S)) * valid,
  }
  return ControllerResult(
    name=name,
    metrics=metrics_lib.StrideMetrics(**fields),
    extra=extra,
    fell=np.isin(np.arange(W), list(fell)),
    lds=np.full(W, np.nan),
    forecast=None,
    knee_curve=np.zeros((2, 11)),
    knee_strides=0,
    fig4_observations=None,
    body_mass=70.0,
  )


@pytest.fixture(scope="module")
def table(tmp_path_factory):
  out = tmp_path_factory.mktemp("report")
  rng = np.random.default_rng(0)
  level = rng.normal(1000.0, 150.0, W)  # strong walker effect
  counts = _counts(rng)
  no_strides = np.array(counts)
  no_strides[3] = 0  # walker 3 has no counted stride under mpip_muscle
  spec = {  # name: (impulse scale, stride-time scale, counts, fell)
    "passive": (1.0, 1.0, counts, ()),
    "quasi_passive": (1.04, 1.0, _counts(rng), ()),
    "reactive_ip": (1.05, 1.0, _counts(rng), ()),
    "mpip_knee": (1.02, 1.04, _counts(rng), (5,)),
    "best_fixed_knee": (0.98, 1.015, _counts(rng), ()),
    "mpip_muscle": (1.0, 1.06, no_strides, ()),
    "best_fixed_muscle": (0.97, 1.0, _counts(rng), ()),
    "mpip_intact_knee": (1.03, 1.0, _counts(rng), ()),
    "best_fixed_intact_knee": (1.04, 1.0, _counts(rng), ()),  # no reduction to capture
  }
  results = {
    name: _result(name, level, sc, ts, c, rng, fell) for name, (sc, ts, c, fell) in spec.items()
  }
  cfg = config.Config()
  cfg = dataclasses.replace(
    cfg, out_dir=str(out), name="t", eval=dataclasses.replace(cfg.eval, walkers=W)
  )
  (out / "t").mkdir()
  summary = report.tabulate(cfg, results, {"r": 0.5})
  md = (out / "t" / "table1.md").read_text()
  with open(out / "t" / "table1.csv") as f:
    rows = list(csv.DictReader(f))
  return results, summary, md, rows


def _hand_walker(res, key, per_second):
  """Per-walker values by loops: mean over counted strides, or summed impulse / summed time."""
  vals = res.extra[key] if key in res.extra else getattr(res.metrics, key)
  out = []
  for w in range(W):
    v = [vals[w, k] for k in range(S) if res.metrics.valid[w, k]]
    t = [res.metrics.stride_time[w, k] for k in range(S) if res.metrics.valid[w, k]]
    out.append(math.nan if not v else sum(v) / (sum(t) if per_second else len(v)))
  return np.array(out)


def _rows(summary):
  return {r["controller"]: r for r in summary["rows"]}


@pytest.mark.parametrize(
  "name, base, key",
  [
    ("mpip_knee", "passive", "knee_cost_impulse"),
    ("mpip_muscle", "passive", "muscle_impulse_r"),
    ("mpip_muscle", "quasi_passive", "muscle_impulse_r"),
    ("reactive_ip", "quasi_passive", "knee_contact_impulse_l"),
  ],
)
def test_walker_level_differences_equal_scipy(table, name, base, key):
  results, summary, _, _ = table
  pair = _rows(summary)[name]["paired"][base][key]
  for per_second, label in ((False, "per_stride"), (True, "per_second")):
    x = _hand_walker(results[name], key, per_second)
    b = _hand_walker(results[base], key, per_second)
    keep = ~np.isnan(x) & ~np.isnan(b)
    ref = scipy_stats.ttest_rel(x[keep], b[keep]).confidence_interval(0.95)
    d = x[keep] - b[keep]
    lo, hi = scipy_stats.t.interval(0.95, d.size - 1, loc=d.mean(), scale=scipy_stats.sem(d))
    got = pair[label]
    assert got["n"] == keep.sum() == (W - 1 if name == "mpip_muscle" else W)
    assert got["dropped"] == W - keep.sum()
    assert got["mean"] == pytest.approx(d.mean(), rel=1e-10)
    for a, r in ((got["ci_low"], ref.low), (got["ci_high"], ref.high)):
      assert a == pytest.approx(r, rel=1e-10)
    assert got["ci_low"] == pytest.approx(lo, rel=1e-10)
    assert got["ci_high"] == pytest.approx(hi, rel=1e-10)
    assert got["percent"] == pytest.approx(100 * d.mean() / b[keep].mean(), rel=1e-10)


def test_per_second_differs_from_per_stride_when_strides_lengthen(table):
  _, summary, _, _ = table
  pair = _rows(summary)["mpip_muscle"]["paired"]["passive"]["muscle_impulse_r"]
  # the same impulses per stride on 6% longer strides: per second about 6% less
  assert abs(pair["per_stride"]["percent"]) < 3.0
  assert -9.0 < pair["per_second"]["percent"] < -3.0
  assert _rows(summary)["mpip_knee"]["paired"]["passive"]["walking_speed"]["per_second"] is None


def test_stride_level_difference_is_kept_and_narrower(table):
  results, summary, _, rows = table
  r = _rows(summary)["quasi_passive"]
  stride = r["knee_cost_impulse"]["difference"]  # strides paired by walker and stride index
  walker = r["paired"]["passive"]["knee_cost_impulse"]["per_stride"]
  assert stride["n"] > walker["n"] == W
  assert walker["ci_high"] - walker["ci_low"] > stride["ci_high"] - stride["ci_low"]
  line = next(
    x for x in rows if x["controller"] == "quasi_passive" and x["metric"] == "knee_cost_impulse"
  )
  assert float(line["passive_stride_diff_mean"]) == pytest.approx(stride["mean"], rel=1e-12)
  assert int(line["passive_stride_pairs"]) == stride["n"]
  assert float(line["passive_walker_diff"]) == pytest.approx(walker["mean"], rel=1e-12)
  assert int(line["passive_walker_walkers"]) == W
  assert line["quasi_passive_walker_diff"] == ""  # not against itself
  assert "passive" not in _rows(summary)["passive"]["paired"]


def test_csv_has_both_baselines_per_stride_and_per_second(table):
  _, summary, _, rows = table
  pair = _rows(summary)["mpip_knee"]["paired"]
  line = next(
    x for x in rows if x["controller"] == "mpip_knee" and x["metric"] == "muscle_impulse_r"
  )
  for b in ("passive", "quasi_passive"):
    for per, label in (("walker", "per_stride"), ("walker_per_s", "per_second")):
      d = pair[b]["muscle_impulse_r"][label]
      assert float(line[f"{b}_{per}_diff"]) == pytest.approx(d["mean"], rel=1e-12)
      assert float(line[f"{b}_{per}_ci_low"]) == pytest.approx(d["ci_low"], rel=1e-12)
      assert float(line[f"{b}_{per}_percent"]) == pytest.approx(d["percent"], rel=1e-12)
  # the second baselines, walker-level, on the cost's measure
  for second in report.SECOND_BASELINES:
    got = summary[f"walker_vs_{second}"]["mpip_knee"]
    assert got["measure"] == "knee_cost_impulse"
    x = _hand_walker(_table_results(table)["mpip_knee"], "knee_cost_impulse", False)
    b = _hand_walker(_table_results(table)[second], "knee_cost_impulse", False)
    assert got["per_stride"]["mean"] == pytest.approx(np.mean(x - b), rel=1e-10)


def _table_results(table):
  return table[0]


def test_markdown_says_walker_level_and_counts_walkers(table):
  _, summary, md, _ = table
  assert "paired over walkers, 95% CI, n walkers" in md
  line = next(x for x in md.splitlines() if x.startswith("| mpip_muscle "))
  d = _rows(summary)["mpip_muscle"]["paired"]["passive"]["muscle_impulse_r"]["per_stride"]
  assert (
    f"Δ {d['mean']:.3g} [{d['ci_low']:.3g}, {d['ci_high']:.3g}] ({d['percent']:+.1f}%, {W - 1} w)"
    in line
  )
  assert "Δ/s " in line
  # the quasi-passive table and the fall: mpip_knee's walker 5 fell, its strides before count
  assert "Paired against quasi-passive" in md
  assert _rows(summary)["mpip_knee"]["falls"] == 1
  assert (
    _rows(summary)["mpip_knee"]["paired"]["passive"]["knee_cost_impulse"]["per_stride"]["n"] == W
  )


def test_captured_fraction_matches_ratio_ci(table):
  results, summary, md, rows = table
  assert json.loads(json.dumps(summary, default=float))["captured"][0]["measure"]  # summary.json
  caught = {c["controller"]: c for c in summary["captured"]}
  assert set(caught) == {"mpip_knee", "mpip_muscle", "mpip_intact_knee"}
  for name, yard, key in [c for c in report.CAPTURED if c[0] in results]:
    for per_second, label in ((False, "per_stride"), (True, "per_second")):
      x, y, b = (_hand_walker(results[r], key, per_second) for r in (name, yard, "quasi_passive"))
      keep = ~np.isnan(x) & ~np.isnan(y) & ~np.isnan(b)
      ref = st.ratio_ci(x[keep] - b[keep], y[keep] - b[keep])
      got = caught[name][label]
      assert got["n"] == keep.sum()
      assert got["estimate"] == pytest.approx(
        np.mean((x - b)[keep]) / np.mean((y - b)[keep]), rel=1e-10
      )
      assert got["bounded"] == ref.bounded
      if ref.bounded:
        assert got["ci_low"] == pytest.approx(ref.ci_low, rel=1e-10)
  # mpip_knee made a walker fall that quasi-passive did not: not admissible, said so
  assert not caught["mpip_knee"]["admissible"] and caught["mpip_muscle"]["admissible"]
  assert all(c["yardstick_admissible"] for c in caught.values())
  assert "mpip_knee, knee_cost_impulse: captured" in md and "NOT ADMISSIBLE" in md
  k = caught["mpip_knee"]["per_stride"]
  assert k["bounded"]
  want = f"captured: {100 * k['estimate']:.1f}% [{100 * k['ci_low']:.1f}, {100 * k['ci_high']:.1f}]% of the best fixed curve's"
  assert want in md
  line = next(
    x for x in rows if x["controller"] == "mpip_knee" and x["metric"] == "knee_cost_impulse"
  )
  assert line["captured_yardstick"] == "best_fixed_knee"
  assert float(line["captured_percent"]) == pytest.approx(100 * k["estimate"], rel=1e-12)
  assert float(line["captured_per_s_percent"]) == pytest.approx(
    100 * caught["mpip_knee"]["per_second"]["estimate"], rel=1e-12
  )
  # a yardstick with no real reduction: no bounded interval, said in words
  i = caught["mpip_intact_knee"]["per_stride"]
  assert not i["bounded"] and math.isnan(i["ci_low"])
  assert re.search(
    r"mpip_intact_knee, knee_contact_impulse_l: captured: \S+% \(no bounded 95% CI: mean\(b\) is not significantly nonzero",
    md,
  )


def test_a_3d_table_reports_both_medial_impulses_and_the_medial_rows_capture(table, tmp_path):
  _, _, planar_md, _ = table
  assert "Planar MyoLeg26" in planar_md and "Medial knee impulse l" not in planar_md
  rng = np.random.default_rng(2)
  level = rng.normal(30.0, 5.0, W)
  spec = {
    "passive": 1.0,
    "quasi_passive": 1.02,
    "mpip_medial_knee": 0.95,
    "best_fixed_medial_knee": 0.90,
  }
  results = {
    n: _result(n, level, sc, 1.0, _counts(rng), rng, three_d=True) for n, sc in spec.items()
  }
  cfg = config.Config()
  cfg = dataclasses.replace(
    cfg, out_dir=str(tmp_path), name="t", eval=dataclasses.replace(cfg.eval, walkers=W)
  )
  (tmp_path / "t").mkdir()
  summary = report.tabulate(cfg, results, {})
  md = (tmp_path / "t" / "table1.md").read_text()
  assert "3D MyoLeg26" in md and "Medial knee impulse l (N·m·s)" in md
  assert "Medial knee impulse r (N·m·s)" in md
  row = _rows(summary)["mpip_medial_knee"]
  assert row["medial_knee_impulse_r"]["note"] == ""  # measured: no planar n/a reason
  for key in ("medial_knee_impulse_r", "medial_knee_impulse_l"):
    assert row[key]["available"]
    d = row["paired"]["passive"][key]["per_second"]  # an impulse: per second too
    x, b = (_hand_walker(results[n], key, True) for n in ("mpip_medial_knee", "passive"))
    assert d["mean"] == pytest.approx(np.nanmean(x - b), rel=1e-10)
  (c,) = summary["captured"]
  assert (c["controller"], c["yardstick"], c["measure"]) == (
    "mpip_medial_knee",
    "best_fixed_medial_knee",
    "medial_knee_impulse_r",
  )
  x, y, b = (
    _hand_walker(results[n], "medial_knee_impulse_r", False)
    for n in ("mpip_medial_knee", "best_fixed_medial_knee", "quasi_passive")
  )
  assert c["per_stride"]["estimate"] == pytest.approx(np.mean(x - b) / np.mean(y - b), rel=1e-10)
  walker_vs = summary["walker_vs_quasi_passive"]["mpip_medial_knee"]
  assert walker_vs["measure"] == "medial_knee_impulse_r"
  # the headline and the forest plot gain the medial panel (a planar one keeps its three)
  planar_results = table[0]
  assert all("medial_knee_impulse_r" not in r for r in report.forest_rows(planar_results))
  rows = report.forest_rows(results)
  assert all("medial_knee_impulse_r" in r for r in rows)
  head = headline_lib.headline(results, summary)
  line = next(x for x in headline_lib.closing_lines(head, []) if "mpip_medial_knee " in x)
  cell = next(r for r in rows if r["controller"] == "mpip_medial_knee")["medial_knee_impulse_r"]
  assert "medial knee" in line and f"{cell['per_stride']['percent']:+.1f}%" in line
  assert report.figure_forest(results, str(tmp_path / "forest.png"))


def test_without_the_captured_rows_nothing_is_captured(tmp_path):
  rng = np.random.default_rng(1)
  level = rng.normal(1000.0, 150.0, W)
  results = {n: _result(n, level, 1.0, 1.0, _counts(rng), rng) for n in ("passive", "mpip_knee")}
  cfg = config.Config()
  cfg = dataclasses.replace(
    cfg, out_dir=str(tmp_path), name="t", eval=dataclasses.replace(cfg.eval, walkers=W)
  )
  (tmp_path / "t").mkdir()
  summary = report.tabulate(cfg, results, {})
  assert summary["captured"] == []
  assert summary["walker_vs_quasi_passive"] == {} and summary["walker_vs_reactive_ip"] == {}
  assert set(_rows(summary)["mpip_knee"]["paired"]) == {"passive"}
  md = (tmp_path / "t" / "table1.md").read_text()
  assert "captured:" not in md and "Paired against quasi-passive" not in md
  assert "Δ " in md


def test_forest_plot_shows_each_rows_walker_level_change_vs_quasi_passive(table, tmp_path):
  """The headline figure's numbers are the walker-level paired changes against quasi-passive
  (SciPy's paired t interval, in % of quasi-passive's mean), per stride and per second; a row
  with more falls than quasi-passive is flagged not admissible; the figure is written."""
  results, _, _, _ = table
  rows = {r["controller"]: r for r in report.forest_rows(results)}
  assert "quasi_passive" not in rows and list(rows)[0] == "passive"
  assert not rows["mpip_knee"]["admissible"] and rows["mpip_knee"]["falls"] == 1
  assert rows["best_fixed_knee"]["admissible"]
  for name, key in (("mpip_muscle", "muscle_impulse_r"), ("reactive_ip", "knee_contact_impulse_l")):
    for per_second, label in ((False, "per_stride"), (True, "per_second")):
      x = _hand_walker(results[name], key, per_second)
      b = _hand_walker(results["quasi_passive"], key, per_second)
      keep = ~np.isnan(x) & ~np.isnan(b)
      ref = scipy_stats.ttest_rel(x[keep], b[keep]).confidence_interval(0.95)
      scale = 100.0 / b[keep].mean()
      got = rows[name][key][label]
      assert got["walkers"] == keep.sum()
      assert got["percent"] == pytest.approx((x[keep] - b[keep]).mean() * scale, rel=1e-10)
      assert got["low"] == pytest.approx(ref.low * scale, rel=1e-10)
      assert got["high"] == pytest.approx(ref.high * scale, rel=1e-10)
  path = report.figure_forest(results, str(tmp_path / "forest.png"))
  assert path and (tmp_path / "forest.png").stat().st_size > 10_000
  assert report.figure_forest({"passive": results["passive"]}, str(tmp_path / "x.png")) is None


def test_headline_compares_a_run_with_its_reference(table, tmp_path):
  """headline.json holds the forest rows and the captured fractions; a run compared with itself
  is within every bounded reference interval with zero difference; a value moved outside the
  reference's interval is flagged; an unbounded interval judges nothing."""
  import copy

  from mpipjax.eval import headline

  results, summary, _, _ = table
  head = headline.headline(results, summary)
  path = str(tmp_path / "headline.json")
  headline.save(path, head)
  back = headline.load(path)
  assert back == json.loads(json.dumps(head))  # NaN survives as NaN in both
  assert headline.load(str(tmp_path / "none.json")) is None
  (tmp_path / "bad.json").write_text('{"version": 99}')
  with pytest.raises(ValueError, match="headline version 99, expected 1"):
    headline.load(str(tmp_path / "bad.json"))
  same = headline.compare(back, back)
  assert same and all(r["difference"] == 0.0 for r in same)
  assert all(r["within_reference_ci"] in (True, None) for r in same)
  moved = copy.deepcopy(back)
  cell = next(r for r in moved["rows"] if r["controller"] == "best_fixed_knee")
  c = cell["knee_cost_impulse"]["per_stride"]
  c["percent"] = c["high"] + 1.0
  rows = headline.compare(moved, back)
  hit = [
    r
    for r in rows
    if (r["controller"], r["measure"], r["per"])
    == ("best_fixed_knee", "knee_cost_impulse", "per_stride")
  ]
  assert len(hit) == 1 and hit[0]["within_reference_ci"] is False
  assert hit[0]["difference"] == pytest.approx(c["percent"] - hit[0]["reference"])
  lines = headline.format_comparison(rows)
  assert any("best_fixed_knee" in ln and "OUTSIDE" in ln for ln in lines)
  judged = [r for r in rows if r["within_reference_ci"] is not None]
  assert lines[-1].startswith(f"  {len(judged) - 1} of {len(judged)} headline numbers")
  assert headline.reference_dir("table1_sim").endswith(
    os.path.join("experiments", "results", "table1_sim")
  )
