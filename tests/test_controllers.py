"""Controllers: one pure step signature under jit + scan (+ vmap), bounds, the reactive IP's
command, control rates, the impedance FSM, input errors."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax import controllers as ctl
from mpipjax import enkf, mpc, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.primitives import FitConfig, fit

OBSERVED = [0, 1, 2, 3]
CONTROL = 6


@functools.cache
def _model():
  return fit(synthetic.cyclic_demos(20, seed=0), FitConfig(basis=BasisConfig("vonmises", 8)))


@functools.cache
def _stream(n=150, offset=0.02):
  """Two strides of a held-out walk; the device sees the sensors only (NaN elsewhere)."""
  obs, phase = synthetic.stream(2, seed=3, offset=offset)
  mask = np.zeros(obs.shape, bool)
  mask[:, OBSERVED] = True
  return np.where(mask, obs, np.nan)[:n], mask[:n], obs[:n], phase[:n]


@functools.cache
def _run(name: str, observe_command: bool = False):
  """One jitted `controllers.run` per controller, shared by the tests (fewer compiles)."""
  model = _model()
  fcfg = enkf.FilterConfig(update="sqrt")
  c = {
    "passive": lambda: ctl.passive(model.layout, 0.5, model=model),  # more than allowed
    "reactive_ip": lambda: ctl.reactive_ip(
      model, fcfg, config=ctl.ControllerConfig(observe_command=observe_command)
    ),
    "impedance": lambda: ctl.impedance(model.layout, model=model),
  }[name]()
  return jax.jit(lambda k, o, m: ctl.run(c, k, o, m))


def _check_commands(cmds, lo, hi):
  cmds = np.asarray(cmds)
  assert cmds.ndim == 2 and cmds.shape[1] == 1
  assert np.all(np.isfinite(cmds))
  assert np.all(cmds >= np.asarray(lo) - 1e-7) and np.all(cmds <= np.asarray(hi) + 1e-7)


def test_every_controller_runs_under_jit_and_scan_within_bounds():
  model = _model()
  obs, mask, truth, _ = _stream()
  lo, hi = ctl.command_bounds(model, (CONTROL,))
  fcfg = enkf.FilterConfig(update="sqrt")
  out = {}
  for name in ("passive", "reactive_ip", "impedance"):
    _, cmds, info = _run(name)(jax.random.PRNGKey(0), obs, mask)
    _check_commands(cmds, lo, hi)
    assert info.raw_command.shape == cmds.shape and info.clipped.shape == (len(obs),)
    out[name] = (np.asarray(cmds), info)
  # The passive command was clipped to the trained maximum at every tick.
  np.testing.assert_allclose(out["passive"][0], float(hi[0]))
  assert np.all(out["passive"][1].clipped)
  # The reactive IP follows the walk's true control once the phase has locked on.
  ip = out["reactive_ip"][0][30:, 0]
  rmse = np.sqrt(np.mean((ip - truth[30:, CONTROL]) ** 2))
  span = truth[:, CONTROL].max() - truth[:, CONTROL].min()
  print(f"reactive IP control RMSE {rmse:.4f} rad (true control spans {span:.3f} rad)")
  assert rmse < 0.15 * span
  # MPIP: the same signature, batched over two walkers (vmap of the scan).
  mp = ctl.mpip(model, filter_config=fcfg)
  keys = jax.random.split(jax.random.PRNGKey(1), 2)
  o2 = jnp.stack([obs, obs * 1.02])
  _, cmds, info = jax.jit(jax.vmap(lambda k, o: ctl.run(mp, k, o, jnp.asarray(mask))))(keys, o2)
  assert cmds.shape == (2, len(obs), 1)
  for b in range(2):
    _check_commands(cmds[b], lo, hi)
  assert np.all(info.status == mpc.STATUS_OK) and np.all(np.isfinite(info.cost))
  # Knee-force reduction (the default cost) commands less offset than the IP over the walk.
  print("mean command: IP", ip.mean(), "MPIP", float(cmds[0, 30:, 0].mean()))
  assert float(cmds[0, 30:, 0].mean()) < ip.mean()


def _scan_from(controller, state, obs, mask):
  def body(st, inp):
    st, cmd, _ = controller.step(st, *inp)
    return st, cmd

  return jax.lax.scan(body, state, (obs, mask))[1]


def test_mpc_params_in_the_state_let_walkers_walk_different_cost_weights_in_one_program():
  model = _model()
  obs, mask, _, _ = _stream(n=40)
  obs, mask = jnp.asarray(obs), jnp.asarray(mask)
  fcfg = enkf.FilterConfig(update="sqrt")
  knee = mpc.default_params(model)
  muscle = mpc.default_params(model, cost={"muscle_force_reduction": 1.0, "control_change": 0.1})
  keys = jnp.stack([jax.random.PRNGKey(4)] * 2)  # the same filter draws: only the cost differs
  # Reference: two controllers, each built with its own numbers, walked one at a time.
  walk = jax.jit(_scan_from, static_argnums=0)
  ref = []
  for params, key in zip((knee, muscle), keys):
    c = ctl.mpip(model, mpc_params=params, filter_config=fcfg)
    ref.append(np.asarray(walk(c, c.init(key), obs, mask)))
  assert np.max(np.abs(ref[0] - ref[1])) > 1e-3  # the two costs command differently
  # One controller, one batch: walker 0 walks the knee cost, walker 1 the muscle cost.
  c = ctl.mpip(model, mpc_params=knee, filter_config=fcfg)
  batch = jax.jit(jax.vmap(functools.partial(_scan_from, c), in_axes=(0, None, None)))
  stacked = lambda *p: jax.tree.map(lambda *x: jnp.stack(x), *p)
  state = ctl.with_mpc_params(jax.vmap(c.init)(keys), stacked(knee, muscle))
  cmds = np.asarray(batch(state, obs, mask))
  np.testing.assert_allclose(cmds[0], ref[0], atol=2e-5)  # float32: vmapped vs one at a time
  np.testing.assert_allclose(cmds[1], ref[1], atol=2e-5)
  # Other numbers, the same program: no recompilation.
  swapped = np.asarray(batch(ctl.with_mpc_params(state, stacked(muscle, knee)), obs, mask))
  assert batch._cache_size() == 1
  np.testing.assert_allclose(swapped, cmds[::-1], rtol=1e-6, atol=1e-7)
  # Bad numbers are refused before walking, naming the field.
  with pytest.raises(ValueError, match=r"params.cost_weights: expected shape \(2, "):
    ctl.with_mpc_params(state, knee)
  bad = stacked(knee, muscle._replace(signal_horizon=jnp.asarray(1.5)))
  with pytest.raises(
    ValueError,
    match=r"signal_horizon: expected in \(0, 1\] \(phase units\), "
    r"got 1.5 at index 1$",
  ):  # walker 1's
    ctl.with_mpc_params(state, bad)
  bad = stacked(knee._replace(cost_weights=knee.cost_weights.at[2].set(jnp.nan)), muscle)
  with pytest.raises(
    ValueError, match=r"cost_weights: expected finite, got nan at index \(0, 2\)$"
  ):
    ctl.with_mpc_params(state, bad)
  ip = ctl.reactive_ip(model, fcfg)
  with pytest.raises(ValueError, match="state: expected the state of an mpip controller"):
    ctl.with_mpc_params(ip.init(keys[0]), knee)


def test_reactive_ip_command_is_the_forecast_control_mean_and_respects_the_control_rate():
  model = _model()
  obs, mask, _, phase = _stream()
  fcfg = enkf.FilterConfig(update="sqrt")
  # 50 Hz control on 100 Hz demonstrations: the filter advances 2 samples per tick.
  cfg = ctl.ControllerConfig(control_rate=50.0)
  assert cfg.dt_steps(model.layout.sample_rate) == 2.0
  c = ctl.reactive_ip(model, fcfg, config=cfg)
  step = jax.jit(c.step)
  state = c.init(jax.random.PRNGKey(0))
  for t in range(0, 120, 2):
    state, cmd, info = step(state, obs[t], mask[t])
  mean, _ = enkf.forecast(model, state.filter, jnp.zeros(1))
  np.testing.assert_allclose(cmd, mean[0, CONTROL : CONTROL + 1], rtol=1e-6)
  np.testing.assert_allclose(info.raw_command, mean[0, CONTROL : CONTROL + 1], rtol=1e-6)
  err = (float(info.phase) - phase[118] + 0.5) % 1 - 0.5
  assert abs(err) < 0.03, err
  # The same walk at 100 Hz with dt_steps = 1 ends at the same phase.
  _, _, infos = _run("reactive_ip")(jax.random.PRNGKey(0), obs, mask)
  assert abs(float(infos.phase[118]) - float(info.phase)) < 0.03


def test_observe_command_feeds_the_last_command_to_the_filter():
  obs, mask, _, _ = _stream()
  runs = {
    flag: _run("reactive_ip", flag)(jax.random.PRNGKey(0), obs, mask) for flag in (False, True)
  }
  (s0, _, _), (s1, c1, _) = runs[False], runs[True]
  # Observing its own command changes the filter and pins the control channel.
  assert not np.allclose(s0.filter.ensemble, s1.filter.ensemble)
  spread = lambda st: float(np.std(np.asarray(st.filter.weights)[:, 48:56]))
  assert spread(s1) < spread(s0)  # the control weights are observed, hence less uncertain
  assert np.all(np.isfinite(np.asarray(c1)))


def test_impedance_fsm_walks_through_its_four_states_and_holds_on_missing_load():
  model = _model()
  obs, mask, _, _ = _stream()
  params = ctl.default_impedance_params(body_weight=700.0)
  c = ctl.impedance(model.layout, params=params, model=model)
  _, cmds, info = _run("impedance")(jax.random.PRNGKey(0), obs, mask)  # the same defaults
  states = np.asarray(info.status)
  changes = states[np.flatnonzero(np.diff(states)) + 1]
  print("FSM state sequence:", changes)
  assert set(changes) == {0, 1, 2, 3}
  # Only forward transitions, in order: each change moves to the next state (mod 4).
  prev = np.concatenate([[0], changes[:-1]])
  np.testing.assert_array_equal(changes, (prev + 1) % 4)
  lo, hi = ctl.command_bounds(model, (CONTROL,))
  np.testing.assert_allclose(
    np.asarray(cmds)[:, 0], np.clip(np.asarray(params.equilibrium)[states], lo[0], hi[0])
  )
  # Foot load unavailable (NaN): no load-driven transition fires.
  step = jax.jit(c.step)
  s = c.init(jax.random.PRNGKey(0))
  s = s._replace(fsm=jnp.asarray(ctl.LATE_STANCE, jnp.int32))
  y = np.array(obs[60])
  y[0] = y[1] = 0.0  # toe off: would leave late stance ...
  s_off, _, _ = step(s, y, mask[60])
  assert int(s_off.fsm) == ctl.SWING_FLEXION
  y[0] = np.nan  # ... unless the load is unknown
  s_hold, _, _ = step(s, y, mask[60])
  assert int(s_hold.fsm) == ctl.LATE_STANCE


def test_bad_inputs():
  model = _model()
  with pytest.raises(ValueError, match=r"obs: expected shape \(7,\)"):
    ctl.passive(model.layout, 0.0).step(
      ctl.PassiveState(jax.random.PRNGKey(0)), jnp.zeros(5), jnp.ones(7, bool)
    )
  with pytest.raises(ValueError, match="control: unknown channel 'offset'"):
    ctl.passive(model.layout, 0.0, ctl.ControllerConfig(control="offset"))
  with pytest.raises(ValueError, match="control: channel 'knee_force' is in group 'latent'"):
    ctl.reactive_ip(model, config=ctl.ControllerConfig(control="knee_force"))
  with pytest.raises(ValueError, match="control_rate"):
    ctl.ControllerConfig(control_rate=0.0)
  with pytest.raises(ValueError, match="command_lo/command_hi: lo > hi"):
    ctl.reactive_ip(model, config=ctl.ControllerConfig(command_lo=(0.1,), command_hi=(0.0,)))
  with pytest.raises(ValueError, match=r"command_lo: expected 1 value\(s\)"):
    ctl.reactive_ip(model, config=ctl.ControllerConfig(command_lo=(0.1, 0.2)))
  with pytest.raises(ValueError, match="load_channels: unknown channel 'foot_load'"):
    ctl.impedance(model.layout, ctl.ImpedanceConfig(load_channels=("foot_load",)))
  with pytest.raises(ValueError, match="unknown impedance param"):
    ctl.default_impedance_params(stiffness=1.0)
  with pytest.raises(ValueError, match="signal_horizon"):
    ctl.mpip(model, mpc_params=mpc.default_params(model)._replace(signal_horizon=jnp.asarray(-1.0)))


def _load_stream(dt, strikes, stance=0.6, n=None, bw=700.0):
  """Heel and toe force (N) of a foot striking at `strikes` (s) and loaded for `stance` s."""
  n = n or int(round((strikes[-1] + 1.0) / dt))
  t = np.arange(n) * dt
  on = np.zeros(n, bool)
  for s in strikes:
    on |= (t >= s - 1e-9) & (t < s + stance - 1e-9)
  return t, np.stack([0.6 * bw * on, 0.4 * bw * on], 1)


def test_quasi_passive_matches_the_training_policy():
  from mpipjax.sim.prosthesis import StrideOffsetPolicy

  model = _model()
  dt, bw = 1.0 / model.layout.sample_rate, 700.0
  # 0.1: the first strike may come at once; 4.55: chatter inside 0.3 s, ignored
  strikes = [0.1, 1.05, 2.15, 3.05, 4.40, 4.55, 5.45]
  t, load = _load_stream(dt, strikes, bw=bw)
  obs = np.full((len(t), model.layout.n_channels), np.nan)
  obs[:, :2] = load
  mask = np.zeros(obs.shape, bool)
  mask[:, :2] = True
  c = ctl.quasi_passive(
    model.layout,
    ctl.QuasiPassiveConfig(amplitude=0.1, load_channels=("heel_force", "toe_force")),
    body_weight=bw,
  )
  _, cmds, info = jax.jit(lambda k, o, m: ctl.run(c, k, o, m))(jax.random.PRNGKey(0), obs, mask)
  # The reference: the NumPy training policy fed the strikes as the tuning runner detects them.
  pol = StrideOffsetPolicy(quasi_passive=0.1, random=0.0, bounds=(-1.0, 1.0), control_dt=dt)
  pol.reset(1)
  prev, last, ref = False, -1.0, []
  for k, tk in enumerate(t):
    contact = load[k].sum() / bw > 0.1
    hs = contact and not prev and tk - last >= 0.3 - 1e-9
    last = tk if hs else last
    prev = contact
    ref.append(pol(tk, np.array([hs]))[0])
  np.testing.assert_allclose(np.asarray(cmds)[:, 0], ref, atol=1e-6)
  assert np.min(cmds) < -0.099 and np.max(cmds) <= 0.0
  # stride phase: 0 at every heel strike, then rising
  k = int(round(2.15 / dt))
  assert float(info.phase[k]) == 0.0 and 0.0 < float(info.phase[k + 10]) < 0.2
  # One step: jit == eager; an unavailable load fires no strike (the stride clock runs on).
  s = c.init(jax.random.PRNGKey(0))._replace(
    since_strike=jnp.asarray(0.8), struck=jnp.asarray(True)
  )
  y = obs[int(round(0.5 / dt))]
  a = c.step(s, y, mask[0])
  b = jax.jit(c.step)(s, y, mask[0])
  np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b[1]))
  assert float(a[0].since_strike) == pytest.approx(dt)  # loaded: a strike
  y2 = np.array(y)
  y2[0] = np.nan
  held = c.step(s, y2, mask[0])
  assert float(held[0].since_strike) == pytest.approx(0.8 + dt) and not bool(held[0].loaded)
  with pytest.raises(ValueError, match="load_channels: unknown channel 'foot'"):
    ctl.quasi_passive(model.layout, ctl.QuasiPassiveConfig(load_channels=("foot",)))
  with pytest.raises(ValueError, match="width"):
    ctl.QuasiPassiveConfig(width=0.0)
  with pytest.raises(ValueError, match="body_weight"):
    ctl.quasi_passive(
      model.layout, ctl.QuasiPassiveConfig(load_channels=("heel_force",)), body_weight=-1.0
    )


def test_fixed_curve_follows_its_curve_on_the_quasi_passive_clock():
  from mpipjax.eval import best_curve

  model = _model()
  dt, bw = 1.0 / model.layout.sample_rate, 700.0
  t, load = _load_stream(dt, [0.1, 1.05, 2.15, 3.05, 4.40, 4.55, 5.45], bw=bw)
  obs = np.full((len(t), model.layout.n_channels), np.nan)
  obs[:, :2] = load
  mask = np.zeros(obs.shape, bool)
  mask[:, :2] = True
  clock = ctl.QuasiPassiveConfig(amplitude=0.1, load_channels=("heel_force", "toe_force"))
  qp = ctl.quasi_passive(model.layout, clock, body_weight=bw)
  _, ref, ref_info = ctl.run(qp, jax.random.PRNGKey(0), obs, mask)
  # The quasi-passive curve tabulated finely: the quasi-passive controller up to interpolation.
  fine = best_curve.curve(best_curve.quasi_passive_shape(0.1), points=2001)
  fc = ctl.fixed_curve(model.layout, fine, clock, body_weight=bw)
  run = jax.jit(lambda k, o, m: ctl.run(fc, k, o, m))
  _, cmds, info = run(jax.random.PRNGKey(0), obs, mask)
  np.testing.assert_array_equal(np.asarray(info.phase), np.asarray(ref_info.phase))
  np.testing.assert_allclose(np.asarray(cmds), np.asarray(ref), atol=2e-4)
  # jit == eager
  _, eager, _ = ctl.run(fc, jax.random.PRNGKey(0), obs, mask)
  np.testing.assert_allclose(np.asarray(eager), np.asarray(cmds), atol=1e-7)
  # Per-walker curves (with_curves) under vmap equal one controller per curve (vmap == loop),
  # and the curve is linearly interpolated between its points.
  curves = np.stack([np.linspace(-0.1, 0.1, 5), np.array([0.0, 0.05, 0.0, -0.05, 0.0])])
  base = ctl.fixed_curve(model.layout, np.zeros(5), clock, body_weight=bw)
  keys = jax.random.split(jax.random.PRNGKey(0), 2)
  states = ctl.with_curves(jax.vmap(base.init)(keys), curves)

  def walk(s):
    def body(s, inp):
      s, c, i = base.step(s, *inp)
      return s, (c, i.phase)

    return jax.lax.scan(body, s, (jnp.asarray(obs), jnp.asarray(mask)))[1]

  both, phase = jax.jit(jax.vmap(walk))(states)
  for i, c in enumerate(curves):
    one = ctl.run(ctl.fixed_curve(model.layout, c, clock, body_weight=bw), keys[i], obs, mask)
    np.testing.assert_allclose(np.asarray(both[i]), np.asarray(one[1]), atol=1e-7)
    np.testing.assert_allclose(
      np.asarray(both[i])[:, 0], np.interp(np.asarray(phase[i]), np.linspace(0, 1, 5), c), atol=1e-6
    )
  with pytest.raises(ValueError, match="curves: expected finite offsets of shape"):
    ctl.with_curves(jax.vmap(base.init)(keys), curves[:, :3])
  with pytest.raises(ValueError, match="curve: expected a finite 1-D array"):
    ctl.fixed_curve(model.layout, [0.0, np.nan], clock)
  with pytest.raises(ValueError, match="not a fixed_curve controller"):
    ctl.with_curves(jax.vmap(qp.init)(keys), curves)


def test_online_controller_equals_the_jitted_step_bit_for_bit_and_compiles_once():
  model = _model()
  obs, mask, _, _ = _stream(n=30)
  cfg = mpc.MPCConfig(n_candidates=4, iterations=5, optimizer="fista")
  for c in (
    ctl.mpip(model, cfg, filter_config=enkf.FilterConfig(update="sqrt")),
    ctl.impedance(model.layout, model=model),  # int32 and bool leaves besides floats
  ):
    key = jax.random.PRNGKey(4)
    on = ctl.online(c, key)
    step = jax.jit(c.step)
    s, packed, first = c.init(key), on.init(), []
    for t in range(len(obs)):
      s, want, _ = step(s, obs[t], mask[t])
      packed, got = on.step(packed, obs[t], mask[t])
      np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
      first.append(np.asarray(got))
    for a, b in zip(jax.tree.leaves(on.unpack(packed)), jax.tree.leaves(s)):
      assert a.dtype == b.dtype and a.shape == b.shape
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # more streams, from init() again (fresh buffers: the first stream's were donated) and from
    # a re-packed state: the same program (no recompilation), the same first commands
    for packed in (on.init(), on.pack(c.init(key))):
      for t in range(3):
        packed, got = on.step(packed, obs[t], mask[t])
        np.testing.assert_array_equal(np.asarray(got), first[t])
    assert on.step._cache_size() == 1
  # impedance: its floats, its FSM state (int32) and its key (uint32), one buffer each
  assert sorted(b.dtype.kind for b in on.init()) == ["f", "i", "u"]


def test_online_controller_rejects_a_typed_key_and_a_foreign_state():
  model = _model()
  c = ctl.reactive_ip(model, enkf.FilterConfig(update="sqrt"))
  with pytest.raises(ValueError, match="typed PRNG key"):
    ctl.online(c, jax.random.key(0))
  on = ctl.online(c, jax.random.PRNGKey(0))
  with pytest.raises(ValueError, match="leaves"):
    on.pack({"x": jnp.zeros(3)})
