"""The walker's motor and sensory noise (human variability) and the powered prosthesis world:
noise off is the committed walker exactly; noise on is reproducible and paired by walker index
(the same in both engines: tests/test_engines.py); the stride CVs; the [world] torque limit
reaches the compiled actuator."""

import math
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mpipjax import config
from mpipjax.biomech.metrics import StrideWindows
from mpipjax.sim import engines as E
from mpipjax.sim import model as M
from mpipjax.sim import prosthesis as P
from mpipjax.sim import step as St
from mpipjax.sim import variability as V
from mpipjax.sim import walker as W
from mpipjax.sim import world as Wd

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# A 2 s walk of the committed amputee walker recorded before the noise existed (MuJoCo engine,
# one thread, walker 1 on the quasi-passive curve): the starts, results, final states and ctrl.
GOLDEN = os.path.join(ROOT, "tests", "data", "walker_noise_off.npz")


@pytest.fixture(scope="module")
def world():
  params, meta = W.load_params("amputee")
  tm = Wd.make_world(
    M.ModelConfig(
      variant="amputee", visual_meshes=False, ankle_stiffness=meta.get("ankle_stiffness", 225.0)
    )
  )
  return tm, params


def _population(tm, params, n, rng=5):
  b = W.WalkerParams(
    np.repeat(np.asarray(params.reflex)[None], n, 0), np.repeat(np.asarray(params.init)[None], n, 0)
  )
  rng = None if rng is None else np.random.default_rng(rng)
  return b, Wd.initial_states(tm, b, rng, n, joint_sd=0.02, speed_frac=0.05)


def _walk(tm, b, states, noise, duration=2.0, mask=(False, True), **kw):
  pol = P.StrideOffsetPolicy(quasi_passive=0.1, random=0.0, seed=0, mask=list(mask))
  rc = St.RolloutConfig(duration=duration, control_dt=0.01, noise=noise)
  return E.MujocoEngine(tm, rc, nthread=1).run(b, states, prosthesis=pol, log=True, **kw)


@pytest.mark.parametrize(
  "noise", [W.WalkerNoise(), W.WalkerNoise(tau=0.05, seed=3)], ids=["default", "zero_amplitude"]
)
def test_noise_off_is_the_committed_walk_bit_for_bit(world, noise):
  tm, params = world
  g = np.load(GOLDEN)
  b, states = _population(tm, params, 2)
  np.testing.assert_array_equal(states, g["states"])
  res = _walk(tm, b, states, noise)
  for key in ("time_alive", "distance", "effort", "strikes", "commands"):
    np.testing.assert_array_equal(getattr(res, key), g[key], err_msg=key)
  np.testing.assert_array_equal(res.log["state"][:, -1], g["final_state"])
  np.testing.assert_array_equal(res.log["ctrl"], g["ctrl"])


def test_noise_is_reproducible_and_paired_by_walker_index(world):
  tm, params = world
  b, states = _population(tm, params, 2, rng=None)  # two identical starts, both passive
  noise = W.WalkerNoise(motor=0.1, sensory=0.01, tau=0.05, seed=1)
  walk = lambda noise, **kw: _walk(tm, b, states, noise, 1.0, (False, False), **kw).log["ctrl"]
  a = walk(noise)
  np.testing.assert_array_equal(a, walk(noise))
  # identical walkers meet different noise, unless they are given one noise index
  assert not np.array_equal(a[0], a[1])
  same = walk(noise, noise_index=[1, 1])
  np.testing.assert_array_equal(same[0], same[1])
  np.testing.assert_array_equal(same[0], a[1])
  assert not np.array_equal(walk(W.WalkerNoise(motor=0.1, sensory=0.01, tau=0.05, seed=2)), a)
  with pytest.raises(ValueError, match="noise_index"):
    walk(noise, noise_index=[0])


def test_ou_noise_has_unit_variance_and_the_set_correlation():
  noise = W.WalkerNoise(motor=0.1, tau=0.05)
  a = noise.decay(0.01)
  assert a == pytest.approx(math.exp(-0.2)) and W.WalkerNoise().decay(0.01) == 0.0
  keys = jnp.asarray(W.noise_keys(0, np.arange(256)))

  def run(key):
    s0 = W.noise_init(key)
    return jax.lax.scan(lambda s, _: (W.noise_advance(s, a), s.motor[0, 0]), s0, None, 200)[1]

  x = np.asarray(jax.jit(jax.vmap(run))(keys))  # (256 walkers, 200 steps)
  assert np.std(x) == pytest.approx(1.0, abs=0.05)
  lag1 = np.mean(x[:, 1:] * x[:, :-1]) / np.mean(x**2)
  assert lag1 == pytest.approx(a, abs=0.03)
  # walker i's keys do not depend on the population size
  np.testing.assert_array_equal(W.noise_keys(0, [3]), np.asarray(keys[3:4]))


def test_motor_noise_is_signal_dependent_and_sensory_noise_spares_absent_sensors(world):
  tm, _ = world
  noise = W.WalkerNoise(motor=0.5, sensory=0.1)
  ns = W.noise_init(jnp.asarray(W.noise_keys(0, [0])[0]))
  exc = jnp.zeros((2, len(W.MUSCLES))).at[0, :].set(0.6).at[1, 0].set(0.01)
  out = np.asarray(W.noisy_excitation(exc, noise, ns))
  assert np.all(out[1, 1:] == 0.0)  # a silent (missing) muscle stays silent
  assert np.all((out >= 0) & (out <= 1))
  expected = np.clip(0.6 * (1 + 0.5 * np.asarray(ns.motor[0])), 0, 1)
  np.testing.assert_allclose(out[0], expected, rtol=1e-6)
  present = Wd.sensors_present(tm.sensors)
  names = W.sensor_names()
  assert len(names) == len(present) == W.N_SENSORS
  side = tm.model_config.prosthesis_side
  absent = {names[i] for i in np.nonzero(~present)[0]}
  assert absent == {f"mtp_{side}", f"F_SOL_{side}", f"F_GAS_{side}", f"F_FDL_{side}"}
  sd = np.zeros(tm.model.nsensordata, np.float32)
  clean = Wd.walker_sensors(sd, tm.sensors)
  noisy = W.flatten_sensors(W.noisy_sensors(clean, noise, ns, present))
  z = np.asarray(noisy - W.flatten_sensors(clean))
  np.testing.assert_allclose(z, 0.1 * np.asarray(ns.sensory) * present, rtol=1e-5, atol=1e-7)
  # unflatten inverts flatten
  raw = jnp.arange(W.N_SENSORS, dtype=jnp.float32)
  np.testing.assert_array_equal(W.flatten_sensors(W.unflatten_sensors(raw)), raw)


def test_walker_section_maps_to_the_noise_and_checks_it():
  cfg = config.load(
    None,
    [
      "walker.motor_noise=0.05",
      "walker.sensory_noise=0.01",
      "walker.noise_tau=0.04",
      "walker.noise_seed=7",
    ],
  )
  assert cfg.walker.noise() == W.WalkerNoise(motor=0.05, sensory=0.01, tau=0.04, seed=7)
  assert not config.Config().walker.noise().on
  with pytest.raises(ValueError, match="walker.motor_noise"):
    config.load(None, ["walker.motor_noise=-0.1"])
  with pytest.raises(ValueError, match="WalkerNoise.tau"):
    W.WalkerNoise(tau=float("nan"))
  with pytest.raises(ValueError, match="RolloutConfig.noise"):
    St.RolloutConfig(noise=0.1)


def test_stride_cv_on_known_strides():
  dt = 0.01
  lengths = [[100, 110, 90, 100], [100, 100, 100, 100]]
  T = 500
  values = np.zeros((2, T, 1))
  start, stop = np.zeros((2, 6), np.int32), np.zeros((2, 6), np.int32)
  valid = np.zeros((2, 6), bool)
  for w, ls in enumerate(lengths):
    t = 0
    for k, n in enumerate(ls):
      start[w, k], stop[w, k], valid[w, k] = t, t + n, True
      values[w, t : t + n, 0] = 1000.0 if w == 0 else 500.0 + 100.0 * k
      t += n
  out = V.stride_cv(values, ["f"], StrideWindows(start, stop, valid), dt, channel="f")
  cv0 = np.std([1.0, 1.1, 0.9, 1.0], ddof=1) / 1.0
  assert out["stride_time_cv_walkers"][0] == pytest.approx(cv0, rel=1e-6)
  assert out["stride_time_cv_walkers"][1] == 0.0
  assert out["stride_time_cv"] == pytest.approx(cv0 / 2, rel=1e-6)
  assert out["strides"] == [4, 4] and out["walkers_counted"] == 2
  # walker 1's impulses grow with its (equal) strides' force; walker 0's follow its lengths
  assert out["knee_impulse_cv_walkers"][1] > 0.1
  with pytest.raises(ValueError, match="channel"):
    V.stride_cv(values, ["f"], StrideWindows(start, stop, valid), dt)


def test_ankle_work_of_a_known_torque():
  dt, T = 0.01, 200
  t = np.arange(T) * dt
  tau = -100.0 * np.sin(np.pi * t) ** 2  # plantarflexing, peak 100 N·m
  vel = np.full(T, -1.0)  # plantarflexing at 1 rad/s: positive work
  values = np.stack([tau, vel], -1)[None]
  win = StrideWindows(np.array([[0]]), np.array([[100]]), np.array([[True]]))
  out = V.ankle_work(values, ["tau", "vel"], win, dt, 50.0, torque="tau", velocity="vel")
  assert out["peak_pf_torque"] == pytest.approx(100.0, rel=1e-3)
  assert out["peak_pf_torque_per_kg"] == pytest.approx(2.0, rel=1e-3)
  assert out["net_work"] == pytest.approx(50.0, rel=1e-2)  # 100 * mean(sin^2) * 1 s
  assert out["negative_work"] == 0.0 and out["strides"] == 1


def test_world_torque_limit_and_spring_reach_the_compiled_actuator(tmp_path):
  from mpipjax.sim import demos as walks

  path = tmp_path / "powered.toml"
  path.write_text(
    "[world]\nspring_stiffness = 450.0\nspring_damping = 2.5\n"
    "offset_bounds = [-0.25, 0.15]\ntorque_limit = 150.0\n"
  )
  cfg = config.load(str(path))
  _, meta = W.load_params("amputee")
  tm = Wd.make_world(walks.model_config_for(meta, cfg.world))
  m, a = tm.model, tm.spring_actuator
  assert a == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "prosthesis_ankle_r")
  np.testing.assert_allclose(m.actuator_gainprm[a, 0], 450.0)
  np.testing.assert_allclose(m.actuator_biasprm[a, :3], [0.0, -450.0, -2.5])
  np.testing.assert_allclose(m.actuator_ctrlrange[a], [-0.25, 0.15])
  assert m.actuator_ctrllimited[a] and m.actuator_forcelimited[a]
  np.testing.assert_allclose(m.actuator_forcerange[a], [-150.0, 150.0])
  # the limit acts: a deflection asking for 450 * 0.5 N·m gets 150
  d = mujoco.MjData(m)
  d.qpos[:], d.qvel[:] = M.initial_state(m, tm.model_config)
  d.qpos[tm.layout.ankle_qpos[0]], d.ctrl[a] = 0.3, -0.2
  mujoco.mj_forward(m, d)
  assert d.actuator_force[a] == pytest.approx(-150.0)
  # no limit (the default): as before, unlimited
  free = Wd.make_world(walks.model_config_for(meta, config.Config().world)).model
  assert not free.actuator_forcelimited[a]
  with pytest.raises(ValueError, match="world.torque_limit"):
    config.load(None, ["world.torque_limit=0"])
  with pytest.raises(ValueError, match="torque_limit"):
    M.ModelConfig(torque_limit=-1.0)


def _solver_free(mpc: dict) -> dict:
  """An [mpc] section without its solver and Mahalanobis weight: these two configs keep the
  Adam solver (8 x 50) and weight 3 their committed tables were made with, table1_sim.toml moved
  to the exact solver (fista 8 x 5) and re-selected its weight (0.3) on 2026-12-17."""
  weights = dict(mpc["cost"]["weights"], control_mahalanobis=None)
  return dict(mpc, optimizer=None, iterations=None, cost=dict(mpc["cost"], weights=weights))


def _adam_solver(cfg) -> bool:
  m = cfg.mpc
  return (m.optimizer, m.iterations, m.cost.weights.control_mahalanobis) == ("adam", 50, 3.0)


def test_variability_config_walks_with_noise():
  cfg = config.load(os.path.join(ROOT, "configs", "table1_sim_variability.toml"))
  base = config.load(os.path.join(ROOT, "configs", "table1_sim.toml"))
  assert cfg.name == "table1_sim_variability"
  assert cfg.walker.noise() == W.WalkerNoise(motor=0.07, sensory=0.0, tau=0.0, seed=0)
  strip = lambda c: {
    k: _solver_free(v) if k == "mpc" else v
    for k, v in config.to_dict(c).items()
    if k not in ("name", "walker")
  }
  assert strip(cfg) == strip(base)  # only the walker's noise (and the MPC's solver) differ
  assert _adam_solver(cfg)
  assert cfg.walker.params == base.walker.params


def test_powered_config():
  cfg = config.load(os.path.join(ROOT, "configs", "table1_sim_powered.toml"))
  base = config.load(os.path.join(ROOT, "configs", "table1_sim.toml"))
  assert cfg.name == "table1_sim_powered"
  w = cfg.world
  assert (w.spring_stiffness, w.torque_limit, w.offset_bounds) == (450.0, 150.0, (-0.25, 0.15))
  assert cfg.demos.quasi_passive == 0.2 and cfg.demos.shape.amplitude == 0.05
  strip = lambda c: {
    k: (
      dict(v, quasi_passive=None, shape=None)
      if k == "demos"
      else _solver_free(v)
      if k == "mpc"
      else v
    )
    for k, v in config.to_dict(c).items()
    if k not in ("name", "world", "walker", "tune")
  }
  assert _adam_solver(cfg)
  # only the world, its walker (and how it was tuned), the quasi-passive amplitude and the
  # excitation's range about it differ
  assert strip(cfg) == strip(base)
  assert cfg.walker.params == "amputee_powered" and cfg.walker.noise() == base.walker.noise()
  _, meta = W.load_params(cfg.walker.params)
  t = cfg.tune  # the walker was tuned in this world, under this training prosthesis
  assert meta["ankle_stiffness"] == t.stiffness == w.spring_stiffness
  assert meta["torque_limit"] == t.torque_limit == w.torque_limit
  assert tuple(meta["offset_bounds"]) == t.offset_bounds == w.offset_bounds
  assert meta["training_prosthesis"]["quasi_passive"] == t.qp_amplitude == cfg.demos.quasi_passive
  assert meta["training_prosthesis"]["excitation"] == t.excitation == cfg.demos.excitation
  assert meta["mujoco"] == __import__("mujoco").__version__


def test_each_population_meets_its_own_noise():
  n = W.WalkerNoise(motor=0.07, seed=3)
  a, b = n.for_population(100), n.for_population(300)
  assert a == n.for_population(100) and a.seed != b.seed and a.seed != n.seed
  assert (a.motor, a.sensory, a.tau) == (n.motor, n.sensory, n.tau)
  ka, kb = W.noise_keys(a.seed, np.arange(4)), W.noise_keys(b.seed, np.arange(4))
  assert not np.array_equal(ka, kb)  # walker i of two populations: different noise
