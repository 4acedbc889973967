"""The one-at-a-time screen of a walker set's falls (`mpipjax.tune.screen`): its exact McNemar
and Holm numbers against closed forms, its names, and its rollouts against direct engine runs of
the same variants on the same starts."""

import importlib.util
import json
import math
import os

import numpy as np
import pytest

from mpipjax.sim import engines as E
from mpipjax.sim import step as St
from mpipjax.sim import walker as W
from mpipjax.sim import walker_frontal as WF
from mpipjax.sim import world as Wd
from mpipjax.tune import screen
from mpipjax.tune import stages as TS
from mpipjax.tune.config import TuneConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SET_3D = os.path.join(
  ROOT, "experiments", "results", "tune3d", "walker_frontal_1_torsion_20s_sd.json"
)


def test_mcnemar_exact_p_matches_the_binomial_closed_form():
  # two-sided: 2 sum_{k <= min} C(n, k) / 2^n, capped at 1
  closed = lambda b, c: min(
    1.0, 2 * sum(math.comb(b + c, k) for k in range(min(b, c) + 1)) / 2 ** (b + c)
  )
  for worse, better in [(0, 5), (5, 0), (1, 9), (3, 3), (2, 7), (10, 0)]:
    assert screen.mcnemar_p(worse, better) == pytest.approx(closed(worse, better), rel=1e-12)
  assert screen.mcnemar_p(0, 0) == 1.0
  assert screen.mcnemar_p(1, 9) == pytest.approx(22 / 1024)
  with pytest.raises(ValueError, match="worse"):
    screen.mcnemar_p(-1, 2)
  with pytest.raises(ValueError, match="better"):
    screen.mcnemar_p(1, 2.5)


def test_holm_adjusts_by_hand():
  # sorted 0.01, 0.03, 0.04, 0.5 times 4, 3, 2, 1, then the running maximum
  np.testing.assert_allclose(screen.holm([0.01, 0.04, 0.03, 0.5]), [0.04, 0.09, 0.09, 0.5])
  np.testing.assert_allclose(screen.holm([0.3, 0.6]), [0.6, 0.6])
  np.testing.assert_allclose(screen.holm([0.9, 0.8]), [1.0, 1.0])  # capped at 1
  with pytest.raises(ValueError, match="p: expected"):
    screen.holm([0.1, 1.5])


def test_names_and_groups_resolve_to_columns():
  width3d = W.N_REFLEX + WF.N_FRONTAL
  names = screen.multiplier_names(width3d)
  assert names[: W.N_REFLEX] == tuple(W.REFLEX_NAMES) and names[-1] == "f_" + WF.FRONTAL_NAMES[-1]
  assert screen.resolve_names(["frontal"], width3d) == list(range(W.N_REFLEX, width3d))
  assert screen.resolve_names(["sagittal"], width3d) == list(range(W.N_REFLEX))
  assert screen.resolve_names(["all"], W.N_REFLEX) == list(range(W.N_REFLEX))
  assert screen.resolve_names(["f_c0_f", "theta_tgt", "f_c0_f"], width3d) == [0, W.N_REFLEX + 1]
  with pytest.raises(ValueError, match="unknown multiplier 'nope'"):
    screen.resolve_names(["nope"], width3d)
  with pytest.raises(ValueError, match="needs a 3D set"):
    screen.resolve_names(["frontal"], W.N_REFLEX)
  with pytest.raises(ValueError, match="params.reflex: expected 51 or 60 columns, got 7"):
    screen.multiplier_names(7)


def test_screen_equals_direct_runs_of_its_variants_on_the_same_starts():
  tm = Wd.make_world(TS.frontal_world(TuneConfig()))
  params = TS.load_start(SET_3D)
  kw = dict(threads=1, legs=("r",))
  # the right vasti's stance force feedback reversed: the prosthetic-side knee folds within ~1 s
  res = screen.screen(tm, params, ["1_VAS_FG"], [-1.0, 0.05], 2, 1.5, 101, **kw)
  col = W.REFLEX_NAMES.index("1_VAS_FG")
  rc = St.RolloutConfig(duration=1.5)
  for delta, row in zip([None, -1.0, 0.05], [None] + res["variants"]):
    reflex = np.array(params.reflex, np.float32)
    if delta is not None:
      reflex[0, col] += delta
    p = W.tile_params(W.WalkerParams(reflex, np.asarray(params.init)), 2)
    states = Wd.initial_states(tm, p, np.random.default_rng(101), 2, joint_sd=0.02, speed_frac=0.05)
    direct = E.MujocoEngine(tm, rc, nthread=1).run(p, states)
    got = res if row is None else row
    assert got["falls"] == int(direct.fell.sum())
    assert got["time_alive_mean"] == pytest.approx(float(direct.time_alive.mean()), abs=1e-9)
  assert res["falls"] == 0 and res["variants"][0]["falls"] == 2  # the folded knee falls
  v = res["variants"][0]
  assert (v["leg"], v["name"], v["column"], v["worse"], v["better"]) == ("r", "1_VAS_FG", col, 2, 0)
  assert v["value"] == pytest.approx(float(params.reflex[0, col]) - 1.0, abs=1e-6)
  assert not v["in_search_space"] and res["variants"][1]["in_search_space"]  # -0.48; 0.57
  assert res["summary"]["outside_search_space"] == 1
  assert v["p"] == pytest.approx(0.5)  # 2 discordant starts, both worse
  assert v["p_holm"] == pytest.approx(1.0)  # 2 tests: 0.5 x 2
  assert res["summary"]["more_falls"] == 1 and res["summary"]["significantly_more"] == 0
  # one variant per engine run: the same numbers
  one = screen.screen(tm, params, ["1_VAS_FG"], [-1.0, 0.05], 2, 1.5, 101, batch_walkers=2, **kw)
  for a, b in zip(one["variants"], res["variants"]):
    assert a["time_alive_mean"] == b["time_alive_mean"] and a["falls"] == b["falls"]
  for bad, match in [
    (dict(deltas=[0.0]), "deltas"),
    (dict(legs=("x",)), "legs"),
    (dict(n=0), "n: expected"),
    (dict(batch_walkers=1), "batch_walkers"),
  ]:
    args = dict(names=["1_VAS_FG"], deltas=[0.1], n=2, duration=1.5, seed=0) | bad
    with pytest.raises(ValueError, match=match):
      screen.screen(tm, params, **args)


def test_tune_walker_screen_command_writes_its_json(tmp_path):
  path = os.path.join(ROOT, "experiments", "tune_walker.py")
  spec = importlib.util.spec_from_file_location("tune_walker_script_screen", path)
  script = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(script)
  out = tmp_path / "screen.json"
  argv = ["--params", SET_3D, "--model", "amputee_3d", "--names", "f_c0_f", "--deltas", "0.1"]
  argv += ["--legs", "l", "--walkers", "1", "--duration", "0.5", "--threads", "1"]
  res = script.screen_main(argv + ["--out", str(out)])
  saved = json.loads(out.read_text())
  assert saved["variants"] == res["variants"] and len(saved["variants"]) == 1
  v = saved["variants"][0]
  assert (v["leg"], v["name"], v["delta"]) == ("l", "f_c0_f", 0.1)
  assert saved["model"] == "amputee_3d" and saved["starts"] == 1 and saved["duration"] == 0.5
  with pytest.raises(SystemExit):
    script.screen_main(argv[:-4] + ["--deltas", "a,b"])
