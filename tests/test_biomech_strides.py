"""The one stride segmenter (``biomech.strides.cut_strides``) against the two cutters it replaced.

``_old_demo_bounds`` and ``_old_closed_loop_windows`` are frozen copies of the cutters of
``sim.demos`` (threshold + hold) and ``closed_loop`` (hysteresis) as they were before the
segmenter replaced them; the committed demonstrations and Table 1 were cut by them, so the
segmenter with each user's settings (``demos.stride_cut``, ``closed_loop.stride_cut``) must give
the same strides (start, stop, valid) on every signal. Signals: foot loads recorded from the
real walker (``tests/data/stride_loads.npz``: the training prosthesis of ``demos.simulate`` and
passive prostheses in ``closed_loop.run``, with falls, together with the old cutters' outputs of
those runs) and synthetic loads with noise, chatter near the thresholds, toe taps, gaps in
stance and falls.
"""

from pathlib import Path

import numpy as np
import pytest

from mpipjax.biomech import events as E
from mpipjax.biomech import strides as S
from mpipjax.eval import closed_loop
from mpipjax.sim import demos as D

DT = 0.01
DATA = np.load(Path(__file__).parent / "data" / "stride_loads.npz")
BW = float(DATA["body_weight"])  # the amputee model's weight (N)


# ---- frozen reference: the cutters before the refactor --------------------------------------


def _old_heel_strikes(load, threshold=0.1, hold=10, min_gap=30):
  on = np.asarray(load) > threshold
  out = []
  for i in np.nonzero(on[1:] & ~on[:-1])[0] + 1:
    if i + hold <= len(on) and on[i : i + hold].all() and (not out or i - out[-1] >= min_gap):
      out.append(int(i))
  return np.array(out, np.int64)


def _old_demo_bounds(load, t_alive, cfg, control_dt):
  n_ok = int(t_alive / control_dt) - int(0.5 / control_dt)
  strikes = _old_heel_strikes(
    load[: max(n_ok, 0)], hold=int(round(0.1 / control_dt)), min_gap=int(round(0.3 / control_dt))
  )
  out = []
  for a, b in zip(strikes[cfg.skip_strides :], strikes[cfg.skip_strides + 1 :]):
    if cfg.min_stride <= (b - a) * control_dt <= cfg.max_stride:
      out.append((int(a), int(b)))
  return out


def _old_closed_loop_windows(foot_force, t_alive, config, dt, body_weight):
  n_ok = int(t_alive / dt) - (int(0.5 / dt) if t_alive < config.duration else 0)
  ev = E.detect(
    np.asarray(foot_force[: max(n_ok, 0)]),
    0.1 * body_weight,
    0.05 * body_weight,
    int(round(0.1 / dt)),
    int(round(0.1 / dt)),
  )
  hs = E.event_indices(ev.heel_strike)
  hs = hs[hs > 0]
  bounds = [
    (int(a), int(b))
    for a, b in zip(hs[config.skip_strides :], hs[config.skip_strides + 1 :])
    if config.min_stride <= (b - a) * dt <= config.max_stride
  ][: config.max_strides]
  s = config.max_strides
  start, stop, valid = np.zeros(s, np.int32), np.zeros(s, np.int32), np.zeros(s, bool)
  for k, (a, b) in enumerate(bounds):
    start[k], stop[k], valid[k] = a, b, True
  return start, stop, valid


# ---- the segmenter as its two users call it -------------------------------------------------


def _new_demo_bounds(load, t_alive, cfg, control_dt):
  start, stop = S.cut_strides(load, control_dt, D.stride_cut(cfg), t_alive, cfg.duration)
  return [(int(a), int(b)) for a, b in zip(start, stop)]


def _new_closed_loop_windows(foot_force, t_alive, config, dt, body_weight):
  a, b = S.cut_strides(
    foot_force, dt, closed_loop.stride_cut(config), t_alive, config.duration, body_weight
  )
  return S.stride_windows(a, b, config.max_strides)


def _compare(load_bw, t_alive, demo_cfg, cl_cfg):
  """Both users' strides on one load (body weights); returns the strides compared."""
  old = _old_demo_bounds(load_bw, t_alive, demo_cfg, DT)
  assert _new_demo_bounds(load_bw, t_alive, demo_cfg, DT) == old
  force = load_bw * BW
  new = _new_closed_loop_windows(force, t_alive, cl_cfg, DT, BW)
  try:
    ref = _old_closed_loop_windows(force, t_alive, cl_cfg, DT, BW)
  except ValueError:  # the old cutter failed on records of < 2 samples (a fall within 0.5 s)
    assert int(t_alive / DT) - int(0.5 / DT) < 2 and not new[2].any()
    return len(old)
  for x, y in zip(new, ref):
    assert x.dtype == y.dtype
    np.testing.assert_array_equal(x, y)
  return len(old) + int(ref[2].sum())


# ---- synthetic loads ------------------------------------------------------------------------


def _synthetic_load(rng, T):
  """A gait-like foot load (body weights) at 100 Hz with the artefacts of real records."""
  load = np.zeros(T)
  t = int(rng.integers(0, 80))
  while t < T:
    kind = rng.choice(3, p=[0.15, 0.7, 0.15])  # too short, normal, too long strides
    period = int(rng.integers(*((25, 60), (60, 220), (200, 260))[kind]))
    stance = max(int(period * rng.uniform(0.5, 0.7)), 1)
    rise = int(rng.integers(1, 8))
    prof = np.minimum(1.0, np.arange(1, stance + 1) / rise) * rng.uniform(0.8, 1.3)
    fall = int(rng.integers(1, 8))
    prof[-fall:] *= np.linspace(1.0, 0.0, fall + 1)[1:]
    load[t : t + stance] = prof[: T - t]
    if rng.random() < 0.4:  # chatter around the thresholds at touch-down
      n = int(rng.integers(2, 15))
      load[t : t + n] = rng.uniform(0.02, 0.15, n)[: T - t]
    if rng.random() < 0.2:  # an unloaded gap inside stance
      g = t + int(rng.integers(5, max(stance - 5, 6)))
      load[g : g + int(rng.integers(1, 15))] = rng.uniform(0.0, 0.06)
    if rng.random() < 0.3:  # a toe tap in swing
      tap = t + stance + int(rng.integers(1, max(period - stance, 2)))
      load[tap : tap + int(rng.integers(1, 14))] = rng.uniform(0.08, 0.5)
    t += period
  load += rng.normal(0.0, rng.choice([0.0, 0.005, 0.02]), T)
  if rng.random() < 0.3:  # a fall: the load freezes (on the floor or in the air)
    k = int(rng.integers(0, T))
    load[k:] = rng.choice([0.0, load[k]])
  return load


def test_segmenter_reproduces_both_old_cutters_on_synthetic_loads():
  rng = np.random.default_rng(0)
  compared = 0
  for _ in range(1000):
    T = int(rng.integers(100, 1500))
    load = _synthetic_load(rng, T)
    duration = T * DT
    t_alive = duration if rng.random() < 0.5 else float(rng.uniform(0.0, duration))
    t_alive = round(t_alive, 2)
    skip = int(rng.integers(0, 4))
    lo = float(rng.choice([0.3, 0.4, 0.6]))
    hi = float(rng.choice([1.2, 2.0]))
    demo_cfg = D.SimulateConfig(
      duration=duration, skip_strides=skip, min_stride=lo, max_stride=hi, walkers=1
    )
    cl_cfg = closed_loop.ClosedLoopConfig(
      duration=duration,
      skip_strides=skip,
      min_stride=lo,
      max_stride=hi,
      max_strides=int(rng.choice([3, 64])),
    )
    compared += _compare(load, t_alive, demo_cfg, cl_cfg)
  assert compared > 1800  # the cases cut real strides, not just empty records


def test_segmenter_reproduces_both_old_cutters_on_walker_loads():
  loads = [(x, t) for x, t in zip(DATA["demo_load"], DATA["demo_t_alive"])]
  loads += [(f / BW, t) for f, t in zip(DATA["cl_force"], DATA["cl_t_alive"])]
  compared = 0
  for load, t_alive in loads:
    duration = load.size * DT
    for skip, lo, max_strides in ((2, 0.4, 64), (1, 0.6, 64), (0, 0.6, 4), (3, 0.9, 64)):
      demo_cfg = D.SimulateConfig(duration=duration, skip_strides=skip, min_stride=lo)
      cl_cfg = closed_loop.ClosedLoopConfig(
        duration=duration, skip_strides=skip, min_stride=lo, max_strides=max_strides
      )
      compared += _compare(load, float(t_alive), demo_cfg, cl_cfg)
  assert compared > 400


def test_segmenter_reproduces_the_recorded_runs():
  """The strides the old cutters cut in the recorded runs (stored before the refactor)."""
  n = 0
  for load, t_alive, skip, ref in zip(
    DATA["demo_load"], DATA["demo_t_alive"], DATA["demo_skip"], DATA["demo_bounds"]
  ):
    cfg = D.SimulateConfig(duration=12.0, skip_strides=int(skip))
    want = [tuple(ab) for ab in ref.tolist() if ab[0] >= 0]
    assert _new_demo_bounds(load, float(t_alive), cfg, DT) == want
    n += len(want)
  for force, t_alive, skip, raised, ref in zip(
    DATA["cl_force"], DATA["cl_t_alive"], DATA["cl_skip"], DATA["cl_raised"], DATA["cl_windows"]
  ):
    cfg = closed_loop.ClosedLoopConfig(duration=10.0, skip_strides=int(skip))
    got = _new_closed_loop_windows(force, float(t_alive), cfg, DT, BW)
    assert not got[2][16:].any()
    if raised:  # fell at 0.34 s: nothing left to cut
      assert not got[2].any()
    for x, y in zip(got, ref):
      np.testing.assert_array_equal(x[:16], y)
    n += int(ref[2].sum())
  assert n == 50 + 52  # demonstration strides, closed-loop strides


# ---- the segmenter itself -------------------------------------------------------------------


def test_detectors_differ_where_the_load_chatters_or_steps_again_soon():
  load = np.zeros(300)
  load[50:52] = 0.2  # touch-down chatter: above 0.1 for 2 samples, then between off and on
  load[52:55] = 0.07
  load[55:70] = 1.0
  load[82:120] = 1.0  # loaded again after a 0.12 s swing, 0.27 s after the strike at 55
  load[150:162] = 0.5  # a 0.12 s toe tap in swing
  load[200:260] = 1.0
  hold = S.StrideCut(detector="hold")
  hyst = S.StrideCut(detector="hysteresis")
  # hold: the chatter fails the 0.1 s hold, so the strike waits for the load to stay up; the
  # contact at 82 is within 0.3 s of it
  assert S.heel_strikes(load, DT, hold).tolist() == [55, 150, 200]
  # hysteresis: strike at the first crossing (the load between the thresholds keeps contact);
  # stance and swing before 82 are both >= 0.1 s
  assert S.heel_strikes(load, DT, hyst).tolist() == [50, 82, 150, 200]
  # in newtons with body_weight: the same
  assert S.heel_strikes(load * 700.0, DT, hyst, body_weight=700.0).tolist() == [50, 82, 150, 200]
  assert S.heel_strikes(load * 700.0, DT, hold, body_weight=700.0).tolist() == [55, 150, 200]


def test_cut_strides_selects_by_count_duration_and_fall_margin():
  load = np.zeros(1000)
  for t in range(10, 1000, 100):
    load[t : t + 60] = 1.0  # strikes at 10, 110, ..., 910
  cut = S.StrideCut(detector="hysteresis", skip=2, min_stride=0.5, max_stride=1.5)
  a, b = S.cut_strides(load, DT, cut)
  assert a.tolist() == [210, 310, 410, 510, 610, 710, 810] and (b - a == 100).all()
  # a fall at 8.5 s: strikes after 8.0 s are not searched
  a, b = S.cut_strides(load, DT, cut, t_alive=8.5, duration=10.0)
  assert b.max() == 710
  # walked to the end: no margin unless margin_always
  assert S.cut_strides(load, DT, cut, t_alive=10.0, duration=10.0)[0].size == 7
  a, _ = S.cut_strides(load, DT, S.StrideCut(skip=2, margin_always=True), t_alive=9.5)
  assert a.tolist() == [210, 310, 410, 510, 610, 710]
  assert S.cut_strides(load, DT, S.StrideCut(max_strides=2))[0].tolist() == [10, 110]
  assert S.cut_strides(load, DT, S.StrideCut(min_stride=1.01))[0].size == 0
  assert S.cut_strides(load, DT, cut, t_alive=0.3, duration=10.0)[0].size == 0
  no_min = S.StrideCut(min_stance=0.0, min_swing=0.001)
  assert S.heel_strikes(load, DT, no_min).tolist() == list(range(10, 1000, 100))


def test_stride_windows_and_bad_arguments():
  a, b, v = S.stride_windows([3, 40], [40, 90], 4)
  assert a.tolist() == [3, 40, 0, 0] and b.tolist() == [40, 90, 0, 0]
  assert v.tolist() == [True, True, False, False]
  assert a.dtype == np.int32 and v.dtype == bool
  with pytest.raises(ValueError, match="max_strides"):
    S.stride_windows([3, 40], [40, 90], 1)
  with pytest.raises(ValueError, match="detector"):
    S.StrideCut(detector="threshold")
  with pytest.raises(ValueError, match="off <= on"):
    S.StrideCut(on=0.05, off=0.1)
  with pytest.raises(ValueError, match="min_stride"):
    S.StrideCut(min_stride=2.0, max_stride=1.0)
  with pytest.raises(ValueError, match="hold"):
    S.StrideCut(hold=-0.1)
  with pytest.raises(ValueError, match="dt"):
    S.cut_strides(np.zeros(10), 0.0, S.StrideCut())
  with pytest.raises(ValueError, match="load"):
    S.heel_strikes(np.zeros((10, 2)), DT, S.StrideCut())
