"""The two engines (plain MuJoCo in threads, MJX) on one walker step: the same walks from the
same starts and prosthesis, sharding, the fall criterion, heel strikes, the prosthesis kinds."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax.sim import engines as E
from mpipjax.sim import model as M
from mpipjax.sim import prosthesis as P
from mpipjax.sim import step as St
from mpipjax.sim import walker as W
from mpipjax.sim import world as Wd

DURATION = 1.0


def _population(tm, n):
  """``n`` copies of the committed amputee walker from its nominal start."""
  params, _ = W.load_params("amputee")
  batched = W.WalkerParams(
    np.repeat(np.asarray(params.reflex)[None], n, 0), np.repeat(np.asarray(params.init)[None], n, 0)
  )
  return batched, Wd.initial_states(tm, batched, None, n)


@pytest.fixture(scope="module")
def setup():
  params, meta = W.load_params("amputee")
  tm = Wd.make_world(
    M.ModelConfig(
      variant="amputee", visual_meshes=False, ankle_stiffness=meta.get("ankle_stiffness", 225.0)
    )
  )
  n = 3
  reflex = np.repeat(np.asarray(params.reflex)[None], n, 0).copy()
  reflex[2] = 0.0  # no reflexes: no muscle drive, the walker collapses within the second
  batched = W.WalkerParams(reflex, np.repeat(np.asarray(params.init)[None], n, 0))
  states = Wd.initial_states(
    tm, batched, np.random.default_rng(5), n, joint_sd=0.02, speed_frac=0.05
  )
  # walker 1 wears the quasi-passive curve (deterministic: no random offsets), the others 0
  policy = lambda: P.StrideOffsetPolicy(
    quasi_passive=0.1, random=0.0, seed=0, mask=[False, True, False]
  )
  rc = St.RolloutConfig(duration=DURATION, control_dt=0.01)
  out = {}
  for name, runner in (
    ("mujoco", E.MujocoEngine(tm, rc, nthread=1)),
    ("mjx", E.MjxEngine(tm, rc, chunk_seconds=0.5, batch_size=4)),
  ):
    steps = []
    res = runner.run(
      batched,
      states,
      prosthesis=policy(),
      on_step=lambda t, sd, st, ctrl, alive: steps.append(
        (t, np.array(sd), np.array(st[:, : 1 + tm.model.nq]), np.array(ctrl), np.array(alive))
      ),
    )
    out[name] = (res, steps)
  return tm, out


def test_mjx_engine_matches_mujoco_runner(setup):
  tm, out = setup
  a, b = out["mujoco"][0], out["mjx"][0]
  assert a.fell.tolist() == [False, False, True] and b.fell.tolist() == a.fell.tolist()
  np.testing.assert_allclose(b.time_alive, a.time_alive, atol=0.0101)  # within one control step
  np.testing.assert_allclose(b.distance[:2], a.distance[:2], atol=2e-3)
  np.testing.assert_allclose(b.effort[:2], a.effort[:2], rtol=1e-3)
  assert b.strikes.tolist() == a.strikes.tolist()
  for sa, sb in zip(a.strike_times[:2], b.strike_times[:2]):
    np.testing.assert_allclose(sb, sa, atol=1e-9)


def test_mjx_engine_on_step_sees_the_same_walk(setup):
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


def test_mjx_engine_bad_input(setup):
  tm, _ = setup
  rc = St.RolloutConfig(duration=DURATION, control_dt=0.01)
  with pytest.raises(ValueError, match="chunk_seconds"):
    E.MjxEngine(tm, rc, chunk_seconds=0.0)
  with pytest.raises(ValueError, match="batch_size"):
    E.MjxEngine(tm, rc, batch_size=0)
  with pytest.raises(ValueError, match="control_dt"):
    E.MjxEngine(tm, St.RolloutConfig(duration=1.0, control_dt=0.003))
  with pytest.raises(ValueError, match="mask"):
    P.StrideOffsetPolicy(mask=[True, False]).reset(3)


def test_mjx_engine_bad_run_input(setup):
  tm, _ = setup
  batched, states = _population(tm, 3)
  r = E.MjxEngine(tm, St.RolloutConfig(duration=DURATION, control_dt=0.01), batch_size=2)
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


def test_run_refuses_a_prosthesis_it_cannot_run(setup):
  tm, _ = setup
  batched, states = _population(tm, 2)
  eng = E.MujocoEngine(tm, St.RolloutConfig(duration=0.02, control_dt=0.01), nthread=1)
  with pytest.raises(ValueError, match="prosthesis: expected None"):
    eng.run(batched, states, prosthesis=lambda t, s: 0.0)
  with pytest.raises(ValueError, match=r"broadcast to \(2,\)"):
    eng.run(batched, states, prosthesis=np.zeros(3))
  with pytest.raises(ValueError, match="finite"):
    eng.run(batched, states, prosthesis=np.array([0.0, np.nan]))
  bad_init = P.ControlledProsthesis(jnp.zeros(3), lambda c, o: (c, 0.0))
  with pytest.raises(ValueError, match="prosthesis.init"):
    eng.run(batched, states, prosthesis=bad_init)
  with pytest.raises(ValueError, match="prosthesis.every"):
    eng.run(batched, states, prosthesis=bad_init._replace(init=jnp.zeros(2), every=0))
  # a constant offset reaches the spring's ctrl, and the commands are recorded
  r = eng.run(batched, states, prosthesis=np.array([0.05, -0.05]), log=True)
  np.testing.assert_array_equal(r.commands, [[0.05, 0.05], [-0.05, -0.05]])
  np.testing.assert_allclose(r.log["ctrl"][:, :, tm.spring_actuator], r.commands, atol=1e-7)


def test_controlled_prosthesis_ticks_at_its_rate_on_the_mujoco_engine(setup):
  tm, _ = setup
  batched, states = _population(tm, 2)
  eng = E.MujocoEngine(tm, St.RolloutConfig(duration=0.06, control_dt=0.01), nthread=1)
  # a controller that counts its ticks and commands -0.01 rad per tick; it records its count
  step = lambda c, obs: (c + 1.0, -0.01 * (c + 1.0) + 0.0 * obs[0])
  p = P.ControlledProsthesis(jnp.zeros(2), step, every=3, record=lambda c: c[None])
  r = eng.run(batched, states, prosthesis=p, channels=True)
  np.testing.assert_allclose(r.commands[0], [-0.01, -0.01, -0.01, -0.02, -0.02, -0.02])
  np.testing.assert_allclose(r.records[0, :, 0], [1, 1, 1, 2, 2, 2])
  assert r.channels.shape == (2, 6, len(r.channel_names))
  i = r.channel_names.index("prosthesis_offset")
  np.testing.assert_allclose(r.channels[0, :, i], r.commands[0], atol=1e-7)
  # a run does not depend on the engine's earlier runs (its readings start afresh)
  eng.run(batched, states, prosthesis=np.array([0.1, -0.1]), channels=True)
  again = eng.run(batched, states, prosthesis=p, channels=True)
  np.testing.assert_array_equal(again.channels, r.channels)
  np.testing.assert_array_equal(again.commands, r.commands)


def test_fall_criterion_and_heel_strike():
  tm = Wd.make_world(M.ModelConfig(variant="amputee", visual_meshes=False))
  rc = St.RolloutConfig()
  lay = tm.layout
  q = np.zeros((6, tm.model.nq))
  q[:, lay.root_z_qpos] = 0.9
  v = np.zeros((6, tm.model.nv))
  a = np.zeros((6, tm.model.na))
  q[1, lay.root_z_qpos] = 0.59  # below min_pelvis_height
  q[2, lay.root_pitch_qpos] = -1.01  # pitched over
  v[3, 0] = 501.0  # diverged
  a[4, 0] = np.nan  # non-finite
  q[5, 0] = np.inf
  want = [False, True, True, True, True, True]
  assert St.fell(q, v, a, tm, rc, np).tolist() == want
  assert (
    np.asarray(St.fell(jnp.asarray(q), jnp.asarray(v), jnp.asarray(a), tm, rc)).tolist() == want
  )
  idx, leg = tm.sensors, St.strike_leg(tm)
  sd = np.zeros((4, tm.model.nsensordata))
  sd[:, idx.heel[leg]] = 0.5 * idx.total_weight  # every foot loaded
  prev = np.array([False, True, False, False])  # walker 1 was loaded already
  last = np.array([-1.0, -1.0, 0.9, -1.0])  # walker 2 struck 0.1 s ago
  alive = np.array([True, True, True, False])  # walker 3 has fallen
  strike, contact = St.heel_strike(sd, prev, last, 1.0, alive, tm, np)
  assert strike.tolist() == [True, False, False, False] and contact.all()


def test_stride_offset_policy_in_program_matches_numpy():
  """With no random part the in-program policy (MJX) commands the NumPy policy's offsets."""
  import jax

  pol = P.StrideOffsetPolicy(quasi_passive=0.1, random=0.0, bounds=(-0.2, 0.2), first_stride=1.0)
  pol.reset(2)
  with jax.enable_x64(True):
    s = pol.jax_start(2)
    for k in range(150):
      t = k * 0.01
      strike = np.array([k in (20, 130), k == 60])
      got, s = P.StrideOffsetPolicy.jax_step(s, jnp.float64(t), jnp.asarray(strike))
      np.testing.assert_allclose(np.asarray(got), pol(t, strike), atol=1e-12, err_msg=str(k))
  with pytest.raises(ValueError, match="knots"):
    P.StrideOffsetPolicy(knots=2).jax_start(2)


SHARDED_SCRIPT = """
import jax, numpy as np
from mpipjax import parallel
from mpipjax.sim import engines as E, model as M, step as St, walker as W, world as Wd
assert len(jax.devices()) == 2
params, meta = W.load_params("amputee")
tm = Wd.make_world(M.ModelConfig(variant="amputee", visual_meshes=False))
n = 3  # padded to 4 for two devices
batched = W.WalkerParams(np.repeat(np.asarray(params.reflex)[None], n, 0),
                         np.repeat(np.asarray(params.init)[None], n, 0))
# starts at which the two engines agree to rounding over these 5 steps (at some perturbed starts
# they part by ~1e-2 rad within 10 ms, a discrete event; the 1-s walk above bounds it)
states = Wd.initial_states(tm, batched, np.random.default_rng(0), n, joint_sd=0.02,
                           speed_frac=0.05)
noise = W.WalkerNoise(motor=0.2, sensory=0.02, tau=0.03, seed=4)
offsets = np.array([0.0, 0.05, -0.05])
out = {}
for name, rc in (("quiet", St.RolloutConfig(duration=0.05, control_dt=0.01)),
                 ("mujoco", St.RolloutConfig(duration=0.05, control_dt=0.01, noise=noise)),
                 ("mjx", St.RolloutConfig(duration=0.05, control_dt=0.01, noise=noise))):
  eng = (E.MjxEngine(tm, rc, chunk_seconds=0.05, mesh=parallel.batch_mesh()) if name == "mjx"
         else E.MujocoEngine(tm, rc, nthread=1))
  steps = []
  r = eng.run(batched, states, prosthesis=offsets,
              on_step=lambda t, sd, st, c, a: steps.append((np.array(st[:, :1 + tm.model.nq]),
                                                             np.array(c))))
  out[name] = (r, np.array([s for s, _ in steps]), np.array([c for _, c in steps]))
(a, sa, ca), (b, sb, cb), quiet = out["mujoco"], out["mjx"], out["quiet"]
assert sb.shape == (5, 3, 1 + tm.model.nq) and cb.shape == (5, 3, tm.model.nu)
# the noise moves the excitations by far more than the engines differ, and both engines (the
# sharded one with a padded walker) draw the same noise for walker i
assert np.abs(ca - quiet[2]).max() > 0.05
np.testing.assert_allclose(cb, ca, atol=1e-9)
np.testing.assert_allclose(sb, sa, atol=1e-9)
np.testing.assert_allclose(b.distance, a.distance, atol=1e-9)
np.testing.assert_allclose(cb[:, :, tm.spring_actuator], np.broadcast_to(offsets, (5, 3)))
assert np.ptp(sb[-1, :, 1 + tm.layout.root_x_qpos]) > 1e-6  # the walkers differ
print("SHARDED_OK", np.abs(sb - sa).max(), np.abs(cb - ca).max())
"""


def test_mjx_engine_sharded_over_two_devices_draws_the_mujoco_engines_noise():
  """One MJX program sharded over two (forced host) devices, 3 walkers padded to 4, with the
  walker's motor and sensory noise: the same walk and excitations as the MuJoCo engine."""
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
  res = subprocess.run(
    [sys.executable, "-c", SHARDED_SCRIPT], capture_output=True, text=True, env=env, timeout=900
  )
  assert res.returncode == 0, res.stderr[-3000:]
  assert "SHARDED_OK" in res.stdout


def test_count_printer_reports_items_done_and_ends_its_line(capsys):
  from mpipjax.sim import engines as engines_lib

  show = engines_lib.count_printer("channels", 3, every_s=0.0)
  for k in range(4):
    show(k)
  err = capsys.readouterr().err
  assert err.endswith("\n") and err.count("\n") == 1
  assert "1/3 walkers" in err and "s left" in err and err.rstrip().split("\r")[-1].count("3/3")


def test_channel_reader_walkers_reads_each_walker_afresh_in_threads(setup):
  # reader.walkers == reset + all() walker by walker (bit for bit), whatever the thread count
  # and whichever other walkers are read with it; the engine's channels are these readings
  tm, _ = setup
  batched, states = _population(tm, 3)
  eng = E.MujocoEngine(tm, St.RolloutConfig(duration=0.3, control_dt=0.01), nthread=2)
  r = eng.run(batched, states, prosthesis=np.array([0.0, 0.05, -0.05]), log=True, channels=True)
  st, u = r.log["state"], r.log["ctrl"]
  serial = E.ChannelReader(tm, nthread=1)
  want = []
  for j in range(3):
    serial.reset()
    want.append(serial.all(st[j], u[j], chunk=16))
  for nthread in (1, 2, 3):
    got = E.ChannelReader(tm, nthread=nthread).walkers(st, u, chunk=16)
    for j in range(3):
      np.testing.assert_array_equal(got[j], want[j])
  alone = E.ChannelReader(tm, nthread=2).walkers([st[2], st[1][:7]], [u[2], u[1][:7]], chunk=16)
  np.testing.assert_array_equal(alone[0], want[2])
  np.testing.assert_array_equal(alone[1], want[1][:7])
  np.testing.assert_array_equal(r.channels[1], E.ChannelReader(tm).walkers([st[1]], [u[1]])[0])
  # the threads keep the caller's x64 context (thread-local): float64 channel math in each
  with jax.enable_x64(True):
    one = E.ChannelReader(tm, dtype=None, nthread=1).walkers(st, u, chunk=16)
    two = E.ChannelReader(tm, dtype=None, nthread=2).walkers(st, u, chunk=16)
  for a, b in zip(one, two):
    np.testing.assert_array_equal(a, b)
  assert np.abs(one[0] - want[0]).max() > 0  # float64 against the float32 reading
  assert E.ChannelReader(tm).walkers([], []) == []
  with pytest.raises(ValueError, match="one series per walker"):
    serial.walkers(st, u[:2])


def test_a_large_controller_state_steps_one_walker_at_a_time(setup):
  # above PER_WALKER_BYTES the engine loops the single-walker step over the walkers (the
  # vmapped program runs out of cache); the walk is the same as the vmapped one's
  tm, _ = setup
  batched, _ = _population(tm, 2)
  states = Wd.initial_states(tm, batched, np.random.default_rng(1), 2, joint_sd=0.02)
  eng = E.MujocoEngine(tm, St.RolloutConfig(duration=0.08, control_dt=0.01), nthread=1)

  def step(c, obs):
    c = 0.5 * c + jnp.sum(obs) * 1e-3
    return c, -0.01 * jnp.tanh(c[0] + c[-1])

  record = lambda c: c[:2]
  runs = {}
  for size in (16, E.PER_WALKER_BYTES // 4 + 1):  # float32 entries: below and above
    p = P.ControlledProsthesis(jnp.zeros((2, size), jnp.float32), step, every=2, record=record)
    assert E.state_bytes_per_walker(p.init) == 4 * size
    assert E.mujoco._HostController(p, eng.reader).looped == (size > 16)
    runs[size] = eng.run(batched, states, prosthesis=p, channels=True)
  small, large = runs.values()
  np.testing.assert_array_equal(large.commands, small.commands)
  np.testing.assert_array_equal(large.records, small.records)
  np.testing.assert_array_equal(large.channels, small.channels)
  assert np.ptp(large.commands[0]) > 0  # the commands moved
  assert not np.array_equal(large.commands[0], large.commands[1])  # each walker its own
