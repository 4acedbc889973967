"""Tests of the reflex walker: purity, jit, delays, a NumPy reference, and a short real rollout."""

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax.sim import walker as W

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _sensor_sequence(n, seed=0):
  """Gait-like synthetic sensors: alternating foot loads, swinging hips and knees, noise."""
  rng = np.random.default_rng(seed)
  t = np.arange(n) * 0.01
  ph = 2 * math.pi * t / 1.1
  out = []
  for k in range(n):
    p = ph[k] + np.array([math.pi, 0.0])  # legs in antiphase
    load = np.clip(1.2 * np.sin(p) + 0.2, 0.0, None) + 0.02 * rng.standard_normal(2)
    out.append(
      W.WalkerSensors(
        trunk_pitch=np.float32(0.1 + 0.05 * math.sin(2 * ph[k])),
        trunk_pitch_vel=np.float32(0.3 * math.cos(2 * ph[k])),
        pelvis_x=np.float32(1.2 * t[k]),
        pelvis_vx=np.float32(1.2 + 0.1 * math.sin(2 * ph[k])),
        load=load.astype(np.float32),
        hip=(0.25 * np.cos(p) + 0.1).astype(np.float32),
        hip_vel=(-0.25 * 2 * math.pi / 1.1 * np.sin(p)).astype(np.float32),
        knee=(-0.6 * np.clip(np.sin(p + 2.0), 0, None) - 0.05).astype(np.float32),
        knee_vel=(0.5 * np.cos(p + 2.0) + 0.05 * rng.standard_normal(2)).astype(np.float32),
        ankle=(0.15 * np.sin(p + 1.0)).astype(np.float32),
        mtp=(0.1 * np.sin(p)).astype(np.float32),
        foot_x=(1.2 * t[k] + 0.3 * np.cos(p)).astype(np.float32),
        foot_vx=(1.2 - 1.2 * np.sin(p)).astype(np.float32),
        muscle_force=np.clip(
          0.3 + 0.3 * np.sin(p)[:, None] + 0.05 * rng.standard_normal((2, 6)), 0, 1
        ).astype(np.float32),
      )
    )
  return out


def _params(seed=1):
  rng = np.random.default_rng(seed)
  reflex = (1.0 + 0.2 * rng.standard_normal((2, W.N_REFLEX))).astype(np.float32)
  init = (1.0 + 0.2 * rng.standard_normal(W.N_INIT)).astype(np.float32)
  return W.WalkerParams(jnp.asarray(reflex), jnp.asarray(init))


@pytest.mark.parametrize(
  "config",
  [
    W.WalkerConfig(),
    W.WalkerConfig(delayed=True, control_dt=0.002),
    W.WalkerConfig(prosthesis_side="r"),
  ],
)
def test_jax_step_matches_numpy_reference(config):
  seq = _sensor_sequence(400)
  params = _params()
  ref = W.NumpyReflexWalker(params, seq[0], config)
  state = W.init_state(params, seq[0], config)
  step = jax.jit(W.step, static_argnums=3)
  switches = 0
  prev = None
  for s in seq[1:]:
    state, exc = step(params, state, s, config)
    exc_ref = ref.step(s)
    np.testing.assert_allclose(np.asarray(exc), exc_ref, atol=2e-5, rtol=1e-4)
    ph = np.stack(
      [
        np.asarray(x)
        for x in (
          state.stance,
          state.swing,
          state.sw1,
          state.sw2,
          state.sw3,
          state.sw4,
          state.sw2_flag,
          state.in_contact,
        )
      ],
      1,
    )
    np.testing.assert_array_equal(ph, ref.phases())
    if prev is not None:
      switches += int(np.any(prev != ph))
    prev = ph
  # The sequence must exercise the phase machine, or the comparison proves little.
  assert switches > 10


def test_step_is_pure_and_jit_matches_eager():
  config = W.WalkerConfig(delayed=True, control_dt=0.005)
  seq = _sensor_sequence(5)
  params = _params()
  state = W.init_state(params, seq[0], config)
  before = jax.tree.map(np.array, state)
  s1, e1 = W.step(params, state, seq[1], config)
  s2, e2 = jax.jit(W.step, static_argnums=3)(params, state, seq[1], config)
  s3, e3 = W.step(params, state, seq[1], config)
  jax.tree.map(np.testing.assert_array_equal, before, jax.tree.map(np.array, state))
  np.testing.assert_allclose(np.asarray(e1), np.asarray(e2), atol=1e-6)
  np.testing.assert_array_equal(np.asarray(e1), np.asarray(e3))
  assert e1.shape == (2, len(W.MUSCLES))
  assert np.all((np.asarray(e1) >= 0) & (np.asarray(e1) <= 1))


def test_vmap_matches_loop():
  config = W.WalkerConfig()
  seq = _sensor_sequence(3)
  ps = [_params(i) for i in range(3)]
  batched = jax.tree.map(lambda *x: jnp.stack(x), *ps)
  sb = jax.tree.map(lambda x: jnp.stack([jnp.asarray(x)] * 3), seq[1])
  s0 = jax.tree.map(lambda x: jnp.stack([jnp.asarray(x)] * 3), seq[0])
  st = jax.vmap(lambda p, s: W.init_state(p, s, config))(batched, s0)
  _, eb = jax.vmap(lambda p, st, s: W.step(p, st, s, config))(batched, st, sb)
  for i, p in enumerate(ps):
    _, e = W.step(p, W.init_state(p, seq[0], config), seq[1], config)
    np.testing.assert_allclose(np.asarray(eb[i]), np.asarray(e), atol=1e-6)


def test_delays_delay_the_response():
  """A step in a sensed muscle force reaches the excitation exactly d control steps later."""
  dt = 0.001
  config = W.WalkerConfig(delayed=True, control_dt=dt)
  base = _sensor_sequence(1)[0]._replace(
    load=np.array([0.0, 1.0], np.float32), muscle_force=np.zeros((2, 6), np.float32)
  )
  params = W.default_params()
  state = W.init_state(params, base, config)
  step = jax.jit(W.step, static_argnums=3)
  kicked = base._replace(muscle_force=np.full((2, 6), 0.5, np.float32))
  sol = W.MUSCLES.index("SOL")
  vas = W.MUSCLES.index("VAS")
  series = []
  for k in range(40):
    state, exc = step(params, state, kicked if k >= 5 else base, config)
    series.append(np.asarray(exc)[1])
  series = np.array(series)

  def onset(col):
    return int(np.argmax(np.abs(series[:, col] - series[0, col]) > 1e-4))

  # SOL: force sensed after LONG (10 ms), output after LONG (10 ms) -> 20 steps; VAS: 5 + 5.
  assert onset(sol) - 5 == config.steps(W.LONG) * 2 == 20
  assert onset(vas) - 5 == config.steps(W.MID) * 2 == 10
  # The non-delayed mode responds in the same step.
  config0 = W.WalkerConfig(control_dt=dt)
  st0 = W.init_state(params, base, config0)
  _, e_base = W.step(params, st0, base, config0)
  _, e_kick = W.step(params, st0, kicked, config0)
  assert abs(float(e_kick[1, sol] - e_base[1, sol])) > 0.1


def test_amputee_has_no_ankle_excitation():
  config = W.WalkerConfig(prosthesis_side="r")
  seq = _sensor_sequence(3)
  params = _params()
  state = W.init_state(params, seq[0], config)
  _, exc = W.step(params, state, seq[1], config)
  exc = np.asarray(exc)
  for m in W.ANKLE_MUSCLES:
    assert exc[0, W.MUSCLES.index(m)] == 0.0
    assert exc[1, W.MUSCLES.index(m)] >= W.BASE_STIM


def test_bad_input_raises():
  with pytest.raises(ValueError, match="prosthesis_side"):
    W.WalkerConfig(prosthesis_side="x")
  with pytest.raises(ValueError, match="control_dt"):
    W.WalkerConfig(control_dt=0.0)
  with pytest.raises(ValueError, match="params.reflex"):
    W.check_params(W.WalkerParams(np.ones((2, 50)), np.ones(W.N_INIT)))
  with pytest.raises(ValueError, match="name: no walker parameter set 'no_such_set'"):
    W.load_params("no_such_set")
  with pytest.raises(ValueError, match="name: no walker set file 'no/such.json'"):
    W.load_params("no/such.json")


def test_a_set_file_loads_by_path_as_the_committed_name_does(tmp_path):
  # walker.params may name a tuner's set file (a 3D set under experiments/results/tune3d/)
  params, meta = W.load_params("amputee")
  path = str(tmp_path / "walker_copy.json")
  W.save_params(path, params, **meta)
  again, meta2 = W.load_params(path)
  np.testing.assert_array_equal(np.asarray(again.reflex), np.asarray(params.reflex))
  np.testing.assert_array_equal(np.asarray(again.init), np.asarray(params.init))
  assert meta2 == meta
  three_d = os.path.join(ROOT, "experiments", "results", "tune3d", "walker_frontal_1_torsion.json")
  p3, m3 = W.load_params(three_d)
  assert m3["model"] == "amputee_3d" and np.shape(p3.reflex) == (2, W.N_REFLEX + W.N_FRONTAL_3D)


@pytest.mark.parametrize("name,variant", [("intact", "intact"), ("amputee", "amputee")])
def test_committed_params_keep_walking_on_cpu(name, variant):
  """A short closed-loop rollout with the committed set walks a few strides on this MuJoCo."""
  from mpipjax.sim import engines as E
  from mpipjax.sim import model as M
  from mpipjax.sim import step as St
  from mpipjax.sim import world as Wd

  params, meta = W.load_params(name)
  assert meta["model"] == variant
  assert meta["mujoco"] and meta["command"] and "seed" in meta
  tm = Wd.make_world(
    M.ModelConfig(
      variant=variant,
      visual_meshes=False,
      timestep=meta["timestep"],
      ankle_stiffness=meta["ankle_stiffness"],
    )
  )
  batched = W.WalkerParams(np.asarray(params.reflex)[None], np.asarray(params.init)[None])
  states = Wd.initial_states(tm, batched, None, 1)
  runner = E.MujocoEngine(
    tm, St.RolloutConfig(duration=6.0, control_dt=meta["control_dt"]), nthread=1
  )
  r = runner.run(batched, states)
  assert not r.fell[0]
  assert r.distance[0] > 4.0  # >= 0.67 m/s over 6 s
  assert r.strikes[0] >= 4  # several right/prosthetic heel strikes


def test_continuation_blends_ankle_from_muscles_to_spring():
  import mujoco

  from mpipjax.sim import continuation as C
  from mpipjax.sim import model as M
  from mpipjax.sim import world as Wd

  cfg = M.ModelConfig(variant="intact", visual_meshes=False)
  tm = Wd.make_world(cfg, continuation_side="r")
  base = Wd.make_world(cfg, continuation_side="r").model
  sol = mujoco.mj_name2id(tm.model, mujoco.mjtObj.mjOBJ_ACTUATOR, "soleus_r")
  sol_l = mujoco.mj_name2id(tm.model, mujoco.mjtObj.mjOBJ_ACTUATOR, "soleus_l")
  tib = mujoco.mj_name2id(tm.model, mujoco.mjtObj.mjOBJ_BODY, "tibia_r")
  C.set_continuation(tm, 0.0, base)
  assert tm.model.actuator_gainprm[tm.spring_actuator, 0] == 0.0
  np.testing.assert_allclose(
    tm.model.actuator_gainprm[sol, 2], base.actuator_gainprm[sol, 2], rtol=1e-6
  )
  C.set_continuation(tm, 1.0, base)
  assert tm.model.actuator_gainprm[sol, 2] < 1e-3
  assert tm.model.actuator_gainprm[sol_l, 2] == base.actuator_gainprm[sol_l, 2]
  assert tm.model.actuator_gainprm[tm.spring_actuator, 0] == cfg.ankle_stiffness
  np.testing.assert_allclose(tm.model.body_mass[tib], cfg.prosthetic_shank_mass)
  # The spring acts: with the ankle deflected from the offset it returns a restoring torque.
  d = mujoco.MjData(tm.model)
  d.qpos[tm.layout.ankle_qpos[0]] = 0.1
  d.ctrl[tm.spring_actuator] = 0.0
  mujoco.mj_forward(tm.model, d)
  assert d.actuator_force[tm.spring_actuator] == pytest.approx(-cfg.ankle_stiffness * 0.1, rel=1e-3)
  with pytest.raises(ValueError, match="a:"):
    C.set_continuation(tm, 1.5, base)
