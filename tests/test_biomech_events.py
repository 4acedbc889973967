"""Gait events (hysteresis, minimum durations, NumPy/JAX) and stride segmentation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax.biomech import events as E
from mpipjax.biomech import strides as St
from mpipjax.sim import model as M
from mpipjax.sim import tracked_motion as R


def _square(T=400, period=100, duty=0.6, amp=600.0, seed=0):
  t = np.arange(T)
  on = (t % period) < duty * period
  rng = np.random.default_rng(seed)
  return np.where(on, amp, 0.0) + rng.normal(0.0, 3.0, T), on


def test_hysteresis_ignores_chatter_between_thresholds():
  f = np.array([0, 12, 7, 11, 8, 30, 6, 9, 4, 2, 12, 20, 20, 3, 0], float)
  c = E.contact_state(f, on_threshold=10.0, off_threshold=5.0)
  # on at the first sample above 10, stays on until a sample below 5
  np.testing.assert_array_equal(c, [0, 1, 1, 1, 1, 1, 1, 1, 0, 0, 1, 1, 1, 0, 0])
  single = E.contact_state(f, on_threshold=10.0, off_threshold=10.0)
  assert np.sum(np.diff(single.astype(int)) != 0) > np.sum(np.diff(c.astype(int)) != 0)


def test_minimum_durations_drop_short_runs():
  f = np.zeros(60)
  f[10:30] = 100.0  # a stance of 20
  f[33:35] = 100.0  # a 2-sample blip in swing: dropped (short stance runs go first)
  f[45:47] = 100.0  # another
  ev = E.detect(f, 10.0, 5.0, min_stance=5, min_swing=5)
  assert E.event_indices(ev.heel_strike).tolist() == [10]
  assert E.event_indices(ev.toe_off).tolist() == [30]
  raw = E.detect(f, 10.0, 5.0, min_stance=1, min_swing=1)
  assert E.event_indices(raw.heel_strike).tolist() == [10, 33, 45]
  g = np.zeros(60)
  g[10:30] = g[32:50] = 100.0  # a 2-sample gap inside stance: filled
  ev = E.detect(g, 10.0, 5.0, min_stance=5, min_swing=5)
  assert E.event_indices(ev.heel_strike).tolist() == [10] and E.event_indices(
    ev.toe_off
  ).tolist() == [50]


def test_numpy_and_jax_agree_and_jit_vmap():
  f, on = _square()
  ev_np = E.detect(f)
  assert isinstance(ev_np.contact, np.ndarray)
  det = jax.jit(lambda x: E.detect(x, 10.0, 5.0, 5, 5))
  ev_j = det(jnp.asarray(f))
  assert isinstance(ev_j.contact, jax.Array)
  for a, b in zip(ev_np, ev_j):
    np.testing.assert_array_equal(a, np.asarray(b))
  np.testing.assert_array_equal(ev_np.contact, on)
  batch = jax.vmap(lambda x: E.detect(x, 10.0, 5.0, 5, 5).heel_strike)(
    jnp.stack([jnp.asarray(f)] * 3)
  )
  assert batch.shape == (3, f.size) and np.all(
    np.asarray(batch).sum(1) == 3
  )  # strikes at 100, 200, 300


def test_bad_arguments():
  with pytest.raises(ValueError, match="off_threshold <= on_threshold"):
    E.detect(np.zeros(10), on_threshold=5.0, off_threshold=10.0)
  with pytest.raises(ValueError, match="min_stance"):
    E.detect(np.zeros(10), min_stance=0)
  with pytest.raises(ValueError, match="1-D"):
    E.detect(np.zeros((10, 2)))


@pytest.fixture(scope="module")
def march():
  cfg = M.ModelConfig()
  m = M.build_model(cfg)
  return R.tracked_motion_mujoco(m, cfg, 2.8)


@pytest.mark.parametrize("decimation", [5, 1])
def test_events_recover_simulator_contacts(march, decimation):
  """Heel strikes / toe offs from the foot-force channels vs the simulator's own contact state
  (a sphere penetrating the floor), both feet, at 100 Hz (the rollouts' recording rate) and at
  the 500 Hz physics rate: every transition within 2 samples, none missed or spurious."""
  names = march.channel_names
  min_len = 50 // (2 * decimation)  # 50 ms
  n_events = 0
  for s, side in enumerate("rl"):
    force = (
      march.values[:, names.index(f"heel_force_{side}")]
      + march.values[:, names.index(f"toe_force_{side}")]
    )[::decimation]
    truth = (march.in_contact[:, 2 * s] | march.in_contact[:, 2 * s + 1])[::decimation]
    # the simulator's sustained transitions: its contact state without runs shorter than 50 ms
    truth = E._drop_short(np, E._drop_short(np, truth, True, min_len), False, min_len)
    prev = np.concatenate([truth[:1], truth[:-1]])
    ev = E.detect(force, min_stance=min_len, min_swing=min_len)
    for det, ref in ((ev.heel_strike, truth & ~prev), (ev.toe_off, ~truth & prev)):
      d, r = E.event_indices(det), E.event_indices(ref)
      assert d.size == r.size and r.size >= 2, (side, d, r)
      assert np.all(np.abs(d - r) <= 2), (side, d, r)
      n_events += r.size
  assert n_events >= 8


def test_stride_segmentation_and_resampling():
  T = 250
  t = np.arange(T, dtype=float)
  values = np.stack([t, 2.0 * t + 1.0], axis=1)
  strikes = [10, 60, 120, 200]
  out = St.strides(values, strikes, dt=0.01, n=11)
  assert out.cycles.shape == (3, 11, 2)
  np.testing.assert_allclose(out.duration, [0.5, 0.6, 0.8])
  # a linear signal is resampled exactly: 0 %..100 % from one strike to the next
  np.testing.assert_allclose(out.cycles[1, :, 0], np.linspace(60, 120, 11))
  np.testing.assert_allclose(out.cycles[2, :, 1], 2.0 * np.linspace(120, 200, 11) + 1.0)
  assert len(St.segment(values, strikes, max_len=60)) == 2
  assert St.segment(values, strikes)[0].shape == (51, 2)
  with pytest.raises(ValueError, match="increasing"):
    St.strides(values, [10, 5], dt=0.01)
  with pytest.raises(ValueError, match="n:"):
    St.resample(values[:5], n=1)
