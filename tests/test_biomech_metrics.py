"""Per-stride gait metrics against hand-computed profiles; planar n/a; t quantiles; summaries."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax.biomech import metrics as mt

DT = 0.01  # s
MASS = 75.0  # kg
BW = MASS * 9.81


def _strides(bounds, n_pad=0):
  start = [a for a, _ in bounds] + [0] * n_pad
  stop = [b for _, b in bounds] + [0] * n_pad
  valid = [True] * len(bounds) + [False] * n_pad
  return mt.StrideWindows(jnp.array(start), jnp.array(stop), jnp.array(valid))


def _triangle(n_time, i0, i1, i2, peak):
  """0 before i0, linear up to ``peak`` at i1, down to 0 at i2 (kinks on samples)."""
  t = np.arange(n_time, dtype=float)
  up = np.clip((t - i0) / (i1 - i0), 0, 1)
  down = np.clip((i2 - t) / (i2 - i1), 0, 1)
  return peak * np.minimum(up, down) * ((t >= i0) & (t <= i2))


# ------------------------------------------------------------------------------------------
# single metrics, closed forms


def test_vertical_knee_impulse_triangle_and_tension_ignored(x64):
  # stride [10, 110] (1 s); triangle 0 -> 2000 N -> 0 over samples 20..60 (0.4 s): 2000*0.4/2 =
  # 400 N·s; a tensile -500 N plateau over samples 70..90 must add nothing.
  f = _triangle(200, 20, 40, 60, 2000.0)
  f[70:91] = -500.0
  s = _strides([(10, 110), (110, 190)], n_pad=2)
  imp = np.asarray(mt.vertical_knee_impulse(f, s, DT))
  np.testing.assert_allclose(imp[0], 400.0, rtol=1e-12)
  np.testing.assert_allclose(imp[1:], 0.0, atol=1e-12)
  # the signed integral keeps the tension (plateau 0.2 s, plus two 0.01 s ramps from 0 to -500 N):
  # the clip is what removed it
  signed = np.asarray(mt.stride_integral(f, s, DT))[0]
  np.testing.assert_allclose(signed, 400.0 - 500.0 * 0.2 - 2 * 500.0 * DT / 2, rtol=1e-12)


def test_impulse_of_a_constant_is_force_times_stride_time_and_both_knees(x64):
  f = np.stack([np.full(300, 800.0), np.full(300, 300.0)], axis=1)  # (T, 2)
  s = _strides([(0, 120), (120, 250)])
  imp = np.asarray(mt.vertical_knee_impulse(f, s, DT))
  np.testing.assert_allclose(imp, [[800 * 1.2, 300 * 1.2], [800 * 1.3, 300 * 1.3]], rtol=1e-12)


def test_muscle_impulse_sums_the_groups(x64):
  groups = np.tile([100.0, 50.0, 400.0, 200.0, 150.0, 300.0], (200, 1))  # (T, 6), sum 1200 N
  s = _strides([(5, 105)])
  np.testing.assert_allclose(mt.muscle_impulse(groups, s, DT), [1200.0 * 1.0], rtol=1e-12)
  np.testing.assert_allclose(
    mt.muscle_impulse(groups.sum(1), s, DT), mt.muscle_impulse(groups, s, DT), rtol=1e-12
  )


def test_prosthetic_impulses_of_sines(x64):
  # |A sin(2 pi t / P)| over one period: 2 A P / pi; half-sine stance GRF over tau: 2 A tau / pi.
  # 1000 samples per period: trapezoid error ~ (pi dt/P)^2 / 12 relative, < 1e-5.
  n, period = 1000, 1.0
  dt = period / n
  t = np.arange(n + 1) * dt
  torque = 80.0 * np.sin(2 * np.pi * t / period)
  s = _strides([(0, n)])
  np.testing.assert_allclose(
    mt.prosthetic_torque_impulse(torque, s, dt), [2 * 80.0 * period / np.pi], rtol=1e-5
  )
  tau = 0.6
  grf = np.where(t <= tau, 900.0 * np.sin(np.pi * t / tau), -3.0)  # -3 N round-off off contact
  np.testing.assert_allclose(
    mt.prosthetic_grf_impulse(grf, s, dt), [2 * 900.0 * tau / np.pi], rtol=1e-5
  )


def test_peak_in_body_weights_and_impact_angle(x64):
  t = np.arange(400)
  heel = 1200.0 * np.sin(np.pi * (t - 100) / 100) * ((t >= 100) & (t <= 200))  # peak at 150
  s = _strides([(100, 200), (200, 300)])
  pk = np.asarray(mt.peak_body_weights(heel, s, MASS))
  np.testing.assert_allclose(pk, [1200.0 / BW, 0.0], rtol=1e-12, atol=1e-12)
  angle = np.zeros(400)
  angle[100], angle[200] = 0.1, -0.05
  np.testing.assert_allclose(
    mt.impact_ankle_angle(angle, s), [np.rad2deg(0.1), np.rad2deg(-0.05)], rtol=1e-12
  )


def test_speed_stance_time_and_symmetry(x64):
  n_time = 400
  x = 1.25 * np.arange(n_time) * DT + 3.0
  s = _strides([(50, 150), (150, 260)])
  np.testing.assert_allclose(mt.walking_speed(x, s, DT), [1.25, 1.25], rtol=1e-12)
  grf = np.zeros((n_time, 2))
  grf[50:110, 0] = 700.0  # right loaded 60 of 100 samples
  grf[150:216, 0] = 700.0  # 66 of 110
  grf[95:145, 1] = 700.0  # left loaded 50 of 100
  grf[200:255, 1] = 700.0  # 55 of 110
  st = np.asarray(mt.stance_time(grf > 20.0, s, DT))
  np.testing.assert_allclose(st, [[0.6, 0.5], [0.66, 0.55]], rtol=1e-12)
  si = np.asarray(mt.symmetry_index(st[:, 0], st[:, 1]))
  np.testing.assert_allclose(si, [2 * 0.1 / 1.1, 2 * 0.11 / 1.21], rtol=1e-12)
  assert float(mt.symmetry_index(1.0, 1.0)) == 0.0
  assert float(mt.symmetry_index(0.0, 0.0)) == 0.0


def test_step_lengths_from_footfalls(x64):
  # right footfalls at x = 0.0 (t=0), 1.3 (t=100); left footfall at x = 0.6 (t=50):
  # right step (left -> right) 0.7 m, left step 0.6 m; stride 2 has no left heel strike.
  n_time = 300
  xr = np.zeros(n_time)
  xr[100:] = 1.3
  xl = np.full(n_time, -0.1)
  xl[50:] = 0.6
  grf_l = np.zeros(n_time)
  grf_l[50:90] = 500.0
  s = _strides([(0, 100), (100, 200)])
  ref, other, found = mt.step_lengths(xr, xl, grf_l > 20.0, s)
  np.testing.assert_allclose(ref, [0.7, 0.0], atol=1e-12)
  np.testing.assert_allclose(other, [0.6, 0.0], atol=1e-12)
  np.testing.assert_array_equal(found, [True, False])
  np.testing.assert_allclose(np.asarray(ref + other)[0], 1.3, atol=1e-12)  # = stride length


def test_falls_and_fall_index():
  assert float(
    mt.falls_per_1000_strides(
      jnp.array([True, False, True, False]), jnp.array([100, 100, 100, 100])
    )
  ) == pytest.approx(5.0)
  assert float(mt.falls_per_1000_strides(jnp.array([False]), jnp.array([0]))) == 0.0
  z = jnp.array([0.9, 0.9, 0.7, 0.4, 0.3, 0.9])
  assert int(mt.first_fall_index(z, 0.5)) == 3
  assert int(mt.first_fall_index(z, 0.1)) == -1


def test_windows_from_heel_strikes():
  s = mt.windows_from_heel_strikes(jnp.array([3, 110, 221, 999, 999]), 3)
  np.testing.assert_array_equal(s.start[:2], [3, 110])
  np.testing.assert_array_equal(s.stop[:2], [110, 221])
  np.testing.assert_array_equal(s.valid, [True, True, False, False])


def test_windows_from_events_mask_and_alive():
  hs = np.zeros(400, bool)
  hs[[5, 115, 228, 340]] = True
  alive = np.arange(400) < 300  # fell at sample 300: the stride closing at 340 is excluded
  w = jax.jit(mt.windows_from_events, static_argnames="max_strides")(
    jnp.asarray(hs), max_strides=5, alive=jnp.asarray(alive)
  )
  np.testing.assert_array_equal(w.start[:3], [5, 115, 228])
  np.testing.assert_array_equal(w.stop[:3], [115, 228, 340])
  np.testing.assert_array_equal(w.valid, [True, True, False, False, False])
  w2 = mt.windows_from_events(jnp.asarray(hs), max_strides=2)  # later strides dropped
  np.testing.assert_array_equal(w2.valid, [True, True])
  np.testing.assert_array_equal(w2.stop, [115, 228])


# ------------------------------------------------------------------------------------------
# medial impulse: n/a for a planar model


def test_medial_knee_impulse_is_not_available_for_a_planar_model(x64):
  s = _strides([(0, 100)])
  moment = np.full(200, 40.0)
  with pytest.raises(mt.MetricUnavailable, match="planar"):
    mt.medial_knee_impulse(moment, s, DT, planar=True)
  with pytest.raises(mt.MetricUnavailable):
    mt.medial_knee_impulse(None, s, DT, planar=False)
  np.testing.assert_allclose(
    mt.medial_knee_impulse(moment, s, DT, planar=False), [40.0], rtol=1e-12
  )

  sig = _gait(n_time=400, seed=0)
  m = mt.stride_metrics(sig, _strides([(20, 130), (130, 245)]), DT, MASS)
  assert m.medial_knee_impulse_r is None and m.medial_knee_impulse_l is None
  summ = mt.summarize_metrics(m)
  assert not summ["medial_knee_impulse_r"].available
  assert "planar" in summ["medial_knee_impulse_r"].note
  assert mt.format_cell(summ["medial_knee_impulse_r"]) == "n/a"
  row = mt.format_row("Passive", [summ["medial_knee_impulse_r"], summ["vertical_knee_impulse_r"]])
  assert row.startswith("| Passive | n/a | ") and "±" in row
  # a 3D model's moment is reported as a number
  m3 = mt.stride_metrics(
    sig._replace(knee_adduction_moment=np.full((400, 2), 30.0)), _strides([(20, 130)]), DT, MASS
  )
  np.testing.assert_allclose(m3.medial_knee_impulse_r, [30.0 * 1.1], rtol=1e-12)


# ------------------------------------------------------------------------------------------
# stride_metrics: consistency, jit, vmap


def _gait(n_time=600, seed=0, n_groups=6):
  rng = np.random.default_rng(seed)
  i = np.arange(n_time)
  t = i * DT
  phase = 2 * np.pi * t / 1.1
  load_r = np.maximum(800 * np.sin(phase), 0.0)
  load_l = np.maximum(800 * np.sin(phase + np.pi * 1.05), 0.0)
  return mt.GaitSignals(
    knee_force_vertical=(
      np.stack([load_r * 1.4 - 50, load_l * 1.3 - 50], 1) + rng.normal(0, 5, (n_time, 2))
    ),
    muscle_forces=np.abs(rng.normal(200, 50, (n_time, 2, n_groups))),
    prosthesis_torque=60 * np.sin(phase + 0.3) + rng.normal(0, 1, n_time),
    grf_vertical=np.stack([load_r, load_l], 1),
    heel_force=np.stack([0.6 * load_r, 0.6 * load_l], 1),
    toe_force=np.stack([0.5 * load_r, 0.5 * load_l], 1),
    ankle_angle=0.2 * np.sin(phase),
    pelvis_x=1.2 * t + 0.01 * np.sin(2 * phase),
    # footfalls: right at samples 0, 110, ... (x = 1.3 k), left at 53, 163, ... (x = 1.3 k + 0.65)
    foot_x=np.stack([(i // 110) * 1.3, ((i + 57) // 110) * 1.3 - 0.65], 1),
  )


def test_stride_metrics_match_the_single_metrics(x64):
  sig = _gait()
  s = _strides([(0, 110), (110, 220), (220, 330)], n_pad=1)
  m = mt.stride_metrics(sig, s, DT, MASS)
  np.testing.assert_allclose(
    m.vertical_knee_impulse_l,
    mt.vertical_knee_impulse(sig.knee_force_vertical[:, 1], s, DT),
    rtol=1e-12,
  )
  np.testing.assert_allclose(
    m.muscle_impulse_r, mt.muscle_impulse(sig.muscle_forces[:, 0], s, DT), rtol=1e-12
  )
  np.testing.assert_allclose(
    m.prosthetic_grf_impulse, mt.prosthetic_grf_impulse(sig.grf_vertical[:, 0], s, DT), rtol=1e-12
  )
  np.testing.assert_allclose(
    m.prosthetic_torque_impulse,
    mt.prosthetic_torque_impulse(sig.prosthesis_torque, s, DT),
    rtol=1e-12,
  )
  np.testing.assert_allclose(
    m.peak_knee_force_r, mt.peak_body_weights(sig.knee_force_vertical[:, 0], s, MASS), rtol=1e-12
  )
  np.testing.assert_allclose(
    m.peak_toe_force_l, mt.peak_body_weights(sig.toe_force[:, 1], s, MASS), rtol=1e-12
  )
  np.testing.assert_allclose(m.walking_speed[:3], 1.2, rtol=2e-3)
  np.testing.assert_allclose(m.stride_time, [1.1, 1.1, 1.1, 0.0], rtol=1e-12)
  np.testing.assert_array_equal(m.valid, [True, True, True, False])
  assert np.all(np.asarray(m.vertical_knee_impulse_r)[3] == 0)  # padding reads 0
  # left foot lands half a stride after the right (x offset 0.65 of a 1.3 m stride)
  np.testing.assert_array_equal(m.steps_found[:3], True)
  np.testing.assert_allclose(m.step_length_r[1:3], 0.65, atol=1e-12)
  np.testing.assert_allclose(m.step_length_l[1:3], 0.65, atol=1e-12)
  np.testing.assert_allclose(m.step_length_symmetry[1:3], 0.0, atol=1e-12)
  # an explicit contact mask equal to the default threshold gives the same metrics
  mc = mt.stride_metrics(sig, s, DT, MASS, contact=np.asarray(sig.grf_vertical) > 20.0)
  jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, b), mc, m)
  np.testing.assert_allclose(m.stance_time_r[:3], m.stance_time_l[:3], atol=0.011)  # same duty
  # the left side as prosthesis swaps the roles
  ml = mt.stride_metrics(sig, s, DT, MASS, prosthesis_side="l")
  np.testing.assert_allclose(
    ml.prosthetic_grf_impulse, mt.prosthetic_grf_impulse(sig.grf_vertical[:, 1], s, DT), rtol=1e-12
  )
  with pytest.raises(ValueError, match="prosthesis_side"):
    mt.stride_metrics(sig, s, DT, MASS, prosthesis_side="x")


def test_stride_metrics_jit_equals_nojit_and_vmap_equals_loop():
  sigs = [_gait(seed=k) for k in range(3)]
  strides = [_strides([(0, 110), (110, 220), (220, 330 + 5 * k)], n_pad=1) for k in range(3)]
  f = lambda sig, s, mass: mt.stride_metrics(sig, s, DT, mass)
  masses = jnp.array([70.0, 75.0, 80.0])
  loop = [
    f(jax.tree.map(jnp.asarray, sig), s, masses[k]) for k, (sig, s) in enumerate(zip(sigs, strides))
  ]
  jf = jax.jit(f)
  for k in range(3):
    jax.tree.map(
      lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-3),
      jf(jax.tree.map(jnp.asarray, sigs[k]), strides[k], masses[k]),
      loop[k],
    )
  stack = lambda trees: jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *trees)
  batched = jax.jit(jax.vmap(f))(stack(sigs), stack(strides), masses)
  jax.tree.map(
    lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-3), batched, stack(loop)
  )
  assert batched.vertical_knee_impulse_r.shape == (3, 4)
  # a second call with new values does not recompile
  n = jf._cache_size()
  jf(jax.tree.map(lambda a: jnp.asarray(a) * 1.1, sigs[0]), strides[0], masses[0])
  assert jf._cache_size() == n


def test_gait_signals_from_sensor_channel_names():
  groups = ("hamstrings", "bifemsh", "vasti", "rectfem", "iliopsoas", "glutmax")
  names = (
    ["heel_force_r", "toe_force_r", "heel_force_l", "toe_force_l", "prosthesis_ankle_angle"]
    + [
      f"{c}_{s}"
      for s in "rl"
      for c in ("knee_reaction_vertical", "knee_contact_vertical", "grf_z", "cop_x")
    ]
    + ["prosthesis_torque"]
    + [f"group_{g}_{s}" for s in "rl" for g in groups]
    + ["pelvis_x", "pelvis_z"]
  )
  values = np.arange(7 * len(names), dtype=float).reshape(7, len(names))
  sig = mt.gait_signals(values, names)
  col = lambda n: values[:, names.index(n)]
  np.testing.assert_array_equal(sig.knee_force_vertical[:, 1], col("knee_reaction_vertical_l"))
  np.testing.assert_array_equal(sig.muscle_forces[:, 1, 3], col("group_rectfem_l"))
  np.testing.assert_array_equal(sig.muscle_forces[:, 0, 5], col("group_glutmax_r"))
  np.testing.assert_array_equal(sig.foot_x[:, 0], col("cop_x_r"))
  np.testing.assert_array_equal(sig.pelvis_x, col("pelvis_x"))
  assert sig.knee_adduction_moment is None
  contact = mt.gait_signals(values, names, knee_force_channel="knee_contact_vertical")
  np.testing.assert_array_equal(contact.knee_force_vertical[:, 0], col("knee_contact_vertical_r"))
  batched = mt.gait_signals(np.stack([values, values], 1), names)  # (T, B, C)
  assert batched.muscle_forces.shape == (7, 2, 2, 6)
  with pytest.raises(ValueError, match="grf_z_l"):
    mt.gait_signals(values[:, 1:], [n for n in names if n != "grf_z_l"][: len(names) - 1])


# ------------------------------------------------------------------------------------------
# host side: summaries


def test_summarize_mean_sd_and_paired_difference_ci():
  stats = pytest.importorskip("scipy.stats")
  rng = np.random.default_rng(3)
  base = rng.normal(1100, 200, (4, 15))
  ctrl = base * 0.85 + rng.normal(0, 40, base.shape)
  valid = np.ones(base.shape, bool)
  valid[0, 10:] = False  # a walker that fell
  bvalid = valid.copy()
  bvalid[3, 14] = False
  s = mt.summarize(ctrl, valid, base, bvalid)
  assert s.n == valid.sum()
  assert s.mean == pytest.approx(ctrl[valid].mean(), rel=1e-12)
  assert s.sd == pytest.approx(ctrl[valid].std(ddof=1), rel=1e-12)
  pair = valid & bvalid
  d = (ctrl - base)[pair]
  lo, hi = stats.t.interval(0.95, d.size - 1, loc=d.mean(), scale=stats.sem(d))
  assert s.difference.n == pair.sum()
  assert s.difference.ci_low == pytest.approx(lo, rel=1e-9)
  assert s.difference.ci_high == pytest.approx(hi, rel=1e-9)
  assert s.difference.percent == pytest.approx(100 * d.mean() / base[pair].mean(), rel=1e-12)
  assert s.difference.ci_high < 0  # a 15% reduction with this spread is clearly significant
  assert mt.format_cell(s).count("±") == 1
  assert "%" in mt.format_difference(s)
  with pytest.raises(ValueError, match="non-finite"):
    mt.summarize(np.array([1.0, np.nan]), np.array([True, True]))
  assert mt.summarize(np.array([1.0, np.nan]), np.array([True, False])).mean == 1.0
  with pytest.raises(ValueError, match="shape"):
    mt.summarize(ctrl, valid, base[:, :3])


def test_format_cell_significant_figures():
  assert mt.format_cell(mt.Summary(1114.3, 209.2, 60)) == "1114 ± 209"
  assert mt.format_cell(mt.Summary(25.12, 4.013, 60)) == "25.1 ± 4.01"
  assert mt.format_cell(mt.Summary(-0.6172, 0.1, 60)) == "-0.617 ± 0.100"
  assert mt.format_cell(mt.Summary(-6.79e-8, 1.0e-7, 60)) == "-6.79e-08 ± 1e-07"
  assert mt.format_cell(None) == "n/a"
