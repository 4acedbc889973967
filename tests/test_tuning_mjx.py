"""The MJX candidate evaluator of the walker tuning (continuation.MjxBatchRunner) against the
plain-MuJoCo one (continuation.BatchRunner): same walkers, same starts, same prosthesis."""

import numpy as np
import pytest

from mpipjax.sim import continuation as C
from mpipjax.sim import model as M
from mpipjax.sim import walker as W

DURATION = 1.0


@pytest.fixture(scope="module")
def setup():
  params, meta = W.load_params("amputee")
  tm = C.tuning_model(
    M.ModelConfig(
      variant="amputee", visual_meshes=False, ankle_stiffness=meta.get("ankle_stiffness", 225.0)
    )
  )
  n = 3
  reflex = np.repeat(np.asarray(params.reflex)[None], n, 0).copy()
  reflex[2] = 0.0  # no reflexes: no muscle drive, the walker collapses within the second
  batched = W.WalkerParams(reflex, np.repeat(np.asarray(params.init)[None], n, 0))
  states = C.initial_states(
    tm, batched, np.random.default_rng(5), n, joint_sd=0.02, speed_frac=0.05
  )
  # walker 1 wears the quasi-passive curve (deterministic: no random offsets), the others 0
  policy = lambda: C.StrideOffsetPolicy(
    quasi_passive=0.1, random=0.0, seed=0, mask=[False, True, False]
  )
  rc = C.RolloutConfig(duration=DURATION, control_dt=0.01)
  out = {}
  for name, runner in (
    ("mujoco", C.BatchRunner(tm, rc, nthread=1)),
    ("mjx", C.MjxBatchRunner(tm, rc, chunk_seconds=0.5, batch_size=4)),
  ):
    steps = []
    res = runner.run(
      batched,
      states,
      offsets=policy(),
      on_step=lambda t, sd, st, ctrl, alive: steps.append(
        (t, np.array(sd), np.array(st[:, : 1 + tm.model.nq]), np.array(ctrl), np.array(alive))
      ),
    )
    out[name] = (res, steps)
  return tm, out


def test_mjx_runner_matches_mujoco_runner(setup):
  tm, out = setup
  a, b = out["mujoco"][0], out["mjx"][0]
  assert a.fell.tolist() == [False, False, True] and b.fell.tolist() == a.fell.tolist()
  np.testing.assert_allclose(b.time_alive, a.time_alive, atol=0.0101)  # within one control step
  np.testing.assert_allclose(b.distance[:2], a.distance[:2], atol=2e-3)
  np.testing.assert_allclose(b.effort[:2], a.effort[:2], rtol=1e-3)
  assert b.strikes.tolist() == a.strikes.tolist()
  for sa, sb in zip(a.strike_times[:2], b.strike_times[:2]):
    np.testing.assert_allclose(sb, sa, atol=1e-9)


def test_mjx_runner_on_step_sees_the_same_walk(setup):
  tm, out = setup
  sa, sb = out["mujoco"][1], out["mjx"][1]
  assert len(sb) == len(sa) == int(round(DURATION / 0.01))
  idx = tm.sensors
  for k in (0, 49, 99):
    ta, sda, sta, ca, aa = sa[k]
    tb, sdb, stb, cb, ab = sb[k]
    assert tb == pytest.approx(ta)
    assert sdb.shape == sda.shape == (3, tm.model.nsensordata)
    for col in idx.heel + idx.toe:  # foot loads within 2 % of body weight (walkers 0, 1)
      np.testing.assert_allclose(sdb[:2, col], sda[:2, col], atol=0.02 * idx.total_weight)
    np.testing.assert_allclose(stb[:2], sta[:2], atol=5e-3)  # time and qpos
    np.testing.assert_allclose(cb[:2], ca[:2], atol=1e-3)  # excitations and the offset
  # the prosthesis: walker 1 follows the quasi-passive curve, walkers 0 and 2 stay at 0
  offs_a = np.array([s[3][:, tm.spring_actuator] for s in sa])
  offs_b = np.array([s[3][:, tm.spring_actuator] for s in sb])
  assert np.all(offs_b[:, [0, 2]] == 0.0) and offs_b[:, 1].min() < -0.05
  np.testing.assert_allclose(offs_b[:, 1], offs_a[:, 1], atol=1e-6)
  assert all(np.isfinite(s[1]).all() and np.isfinite(s[2]).all() for s in sb)


def test_mjx_runner_bad_input(setup):
  tm, _ = setup
  rc = C.RolloutConfig(duration=DURATION, control_dt=0.01)
  with pytest.raises(ValueError, match="chunk_seconds"):
    C.MjxBatchRunner(tm, rc, chunk_seconds=0.0)
  with pytest.raises(ValueError, match="batch_size"):
    C.MjxBatchRunner(tm, rc, batch_size=0)
  with pytest.raises(ValueError, match="control_dt"):
    C.MjxBatchRunner(tm, C.RolloutConfig(duration=1.0, control_dt=0.003))
  with pytest.raises(ValueError, match="mask"):
    C.StrideOffsetPolicy(mask=[True, False]).reset(3)


def test_mjx_runner_bad_run_input(setup):
  tm, _ = setup
  params, _ = W.load_params("amputee")
  states = C.initial_states(tm, params, None, 3)
  batched = W.WalkerParams(
    np.repeat(np.asarray(params.reflex)[None], 3, 0), np.repeat(np.asarray(params.init)[None], 3, 0)
  )
  r = C.MjxBatchRunner(tm, C.RolloutConfig(duration=DURATION, control_dt=0.01), batch_size=2)
  with pytest.raises(ValueError, match="batch_size"):
    r.run(batched, states)
  with pytest.raises(ValueError, match="log"):
    r.run(batched, states, log=True)
  with pytest.raises(ValueError, match="states"):
    r.run(batched, states[:, :5])
  bad = states.copy()
  bad[0, 3] = np.nan
  with pytest.raises(ValueError, match="finite"):
    r.run(batched, bad)
