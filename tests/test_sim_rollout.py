"""Batched MJX rollouts vs the plain-MuJoCo reference, falls, clipping, no recompilation.

One compiled chunk program serves every test here (module-scoped fixture): MJX compiles are the
slow part on CPU.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax.sim import model as M
from mpipjax.sim import rollout as R

CHUNK = 8
EXCITATION = 0.1


def human(params, state, inputs):
  return state + 1.0, params  # constant excitations; the state counts ticks


def prosthesis(state, inputs):
  return state, state  # passive: the offset is the state


@pytest.fixture(scope="module")
def world():
  cfg = M.ModelConfig()
  m = M.build_model(cfg)
  lay = M.layout(m, cfg)
  rc = R.RolloutConfig(chunk_steps=CHUNK, record_every=1, human_every=2, prosthesis_every=2)
  ro = R.make_rollout(m, cfg, human, prosthesis, rc)
  q, v = M.initial_state(m, cfg)
  q[lay.root_z_qpos] -= 0.002  # feet 2 mm into the floor: nonzero contact forces from step 0
  B = 3
  qs = np.tile(q, (B, 1))
  vs = np.tile(v, (B, 1))
  vs[2, lay.root_z_dof] = -40.0  # walker 2 is thrown down: falls within a few steps
  params = jnp.full((B, len(lay.muscle_ctrl)), EXCITATION)
  offsets = jnp.array([0.05, 1.0, 0.0])  # walker 1 asks for an offset beyond the bounds
  st0 = R.init_state(ro, m, qs, vs, jnp.zeros(B), offsets)
  st1, rec1 = ro.chunk(params, st0)
  st2, rec2 = ro.chunk(params, st1)
  return dict(
    cfg=cfg,
    m=m,
    lay=lay,
    ro=ro,
    q=q,
    v=v,
    params=params,
    st0=st0,
    st1=st1,
    st2=st2,
    rec1=rec1,
    rec2=rec2,
  )


def _ch(rec, name):
  return np.asarray(rec.values)[..., rec.channel_names.index(name)]


def test_shapes_and_finiteness(world):
  rec, ro = world["rec1"], world["ro"]
  assert np.asarray(rec.values).shape == (CHUNK, 3, len(ro.slay.channel_names))
  assert rec.channel_names == ro.slay.channel_names
  assert np.all(np.isfinite(np.asarray(rec.values))) and np.all(
    np.isfinite(np.asarray(world["rec2"].values))
  )
  leaves = jax.tree_util.tree_leaves(world["st2"].walkers.data)
  assert all(
    np.all(np.isfinite(np.asarray(x))) for x in leaves if jnp.issubdtype(x.dtype, jnp.floating)
  )
  np.testing.assert_allclose(
    np.asarray(rec.time), np.arange(CHUNK) * world["cfg"].timestep, atol=1e-6
  )
  assert int(world["st2"].step) == 2 * CHUNK


def test_mjx_matches_mujoco_reference(world):
  """The same scheme in plain MuJoCo (float64) and MJX (float32): one step, then a chunk."""
  m, cfg, lay = world["m"], world["cfg"], world["lay"]
  n = 2 * CHUNK
  _, vals, ts, fall = R.rollout_mujoco(
    m,
    cfg,
    world["q"],
    world["v"],
    n,
    human,
    np.full(len(lay.muscle_ctrl), EXCITATION),
    0.0,
    prosthesis,
    0.05,
    world["ro"].config,
  )
  assert fall == -1.0 and vals.shape == (n, len(world["ro"].channel_names))
  mjx_vals = np.concatenate(
    [np.asarray(world["rec1"].values)[:, 0], np.asarray(world["rec2"].values)[:, 0]]
  )
  names = world["ro"].channel_names
  for name, atol in (
    ("pelvis_z", 2e-5),
    ("pelvis_x", 2e-5),
    ("thigh_angle_r", 1e-4),
    ("prosthesis_ankle_angle", 1e-4),
    ("prosthesis_offset", 1e-7),
  ):
    i = names.index(name)
    np.testing.assert_allclose(mjx_vals[:, i], vals[:, i], atol=atol, err_msg=name)
  for name in (
    "heel_force_l",
    "toe_force_l",
    "grf_z_r",
    "knee_reaction_vertical_l",
    "knee_reaction_vertical_r",
    "knee_contact_vertical_l",
    "prosthesis_torque",
    "group_vasti_l",
  ):
    i = names.index(name)
    scale = max(np.abs(vals[:, i]).max(), 1.0)
    # after one step and over the chunk: contact forces within 3 % of their range
    np.testing.assert_allclose(mjx_vals[:2, i], vals[:2, i], atol=0.01 * scale, err_msg=name)
    np.testing.assert_allclose(mjx_vals[:, i], vals[:, i], atol=0.03 * scale, err_msg=name)
  assert vals[0, names.index("grf_z_l")] > 50.0  # the comparison is not of zeros


def test_fallen_walker_is_frozen_and_finite(world):
  st, lay = world["st2"], world["lay"]
  fallen = np.asarray(st.walkers.fallen)
  assert fallen.tolist() == [False, False, True]
  t_fall = float(st.walkers.fall_time[2])
  assert 0.0 < t_fall < CHUNK * world["cfg"].timestep
  assert np.asarray(st.walkers.fall_time[:2]).tolist() == [-1.0, -1.0]
  alive = np.asarray(world["rec1"].alive)
  assert alive[:, :2].all() and not alive[-1, 2]
  z = np.concatenate([_ch(world["rec1"], "pelvis_z"), _ch(world["rec2"], "pelvis_z")])[:, 2]
  k = int(np.argmin(np.concatenate([alive[:, 2], world["rec2"].alive[:, 2]])))
  assert np.all(z[k:] == z[k])  # frozen after the fall
  assert z[k] >= world["ro"].config.fall_height  # the last state before the fall
  qz = float(st.walkers.data.qpos[2, lay.root_z_qpos])
  assert qz == pytest.approx(z[k], abs=1e-6)


def test_controllers_called_at_their_rate_and_offset_clipped(world):
  st = world["st2"]
  # human ticks at steps 0, 2, 4, ...: 2 * CHUNK / 2 ticks for the walkers still up
  assert np.asarray(st.walkers.human[:2]).tolist() == [CHUNK, CHUNK]
  off = _ch(world["rec1"], "prosthesis_offset")
  assert np.allclose(off[:, 0], 0.05) and np.allclose(off[:, 1], world["cfg"].offset_bounds[1])


def test_no_recompilation_between_chunks(world):
  ro = world["ro"]
  size = ro.chunk_jit._cache_size()
  state, rec = R.run(ro, world["params"], world["st2"], CHUNK, progress=False)
  assert ro.chunk_jit._cache_size() == size == 1
  assert np.asarray(rec.values).shape[0] == CHUNK


def test_observed_only_recording_and_bad_inputs(world):
  m, cfg, ro = world["m"], world["cfg"], world["ro"]
  with pytest.raises(ValueError, match="unknown channels"):
    R.make_rollout(m, cfg, human, prosthesis, R.RolloutConfig(channels=("knee_force",)))
  with pytest.raises(ValueError, match="record_every"):
    R.RolloutConfig(chunk_steps=10, record_every=3)
  with pytest.raises(ValueError, match="fall_height"):
    R.RolloutConfig(fall_height=-1.0)
  with pytest.raises(ValueError, match="max_pitch"):
    R.RolloutConfig(max_pitch=0.0)
  with pytest.raises(ValueError, match="leading walker axis"):
    R.init_state(ro, m, world["q"], world["v"], jnp.zeros(3), jnp.zeros(2))
  with pytest.raises(ValueError, match="qpos"):
    R.init_state(ro, m, np.zeros((3, 5)), world["v"], jnp.zeros(3), jnp.zeros(3))
  with pytest.raises(ValueError, match="finite"):
    R.init_state(ro, m, np.full(m.nq, np.nan), world["v"], jnp.zeros(3), jnp.zeros(3))
  with pytest.raises(ValueError, match="params"):
    ro.chunk(jnp.zeros((2, len(world["lay"].muscle_ctrl))), world["st0"])


SHARDED_SCRIPT = """
import os
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)  # float64: equal beyond float32 rounding
from mpipjax.sim import model as M
from mpipjax.sim import rollout as R
assert len(jax.devices()) == 2, jax.devices()
def human(params, state, inputs):
  return state + 1.0, params
def prosthesis(state, inputs):
  return state, state
cfg = M.ModelConfig()
m = M.build_model(cfg)
lay = M.layout(m, cfg)
ro = R.make_rollout(m, cfg, human, prosthesis, R.RolloutConfig(chunk_steps=8, record_every=2))
q, v = M.initial_state(m, cfg)
q[lay.root_z_qpos] -= 0.002
B = 4
vs = np.tile(v, (B, 1))
vs[:, lay.root_x_dof] += np.linspace(-0.2, 0.2, B)   # four different walkers
params = jnp.full((B, len(lay.muscle_ctrl)), 0.1) * jnp.linspace(0.5, 1.5, B)[:, None]
st0 = R.init_state(ro, m, np.tile(q, (B, 1)), vs, jnp.zeros(B), jnp.full(B, 0.05))
st, rec = ro.chunk(params, st0)                       # sharded: 2 walkers per device
assert len(rec.values.sharding.device_set) == 2, rec.values.sharding
ref = [ro.chunk_jit(jax.tree_util.tree_map(lambda x: x[i:i + 1], params),
                    R.RolloutState(jax.tree_util.tree_map(lambda x: x[i:i + 1], st0.walkers),
                                   st0.step)) for i in range(B)]   # one walker at a time
vals = np.asarray(rec.values)
for i, (s1, (v1, t1, a1, x1)) in enumerate(ref):
  np.testing.assert_allclose(vals[:, i], np.asarray(v1)[:, 0], rtol=1e-9, atol=1e-9)
  np.testing.assert_allclose(np.asarray(st.walkers.data.qpos[i]), np.asarray(s1.walkers.data.qpos[0]),
                             rtol=1e-9, atol=1e-12)
assert np.ptp(vals[-1, :, ro.channel_names.index("pelvis_x")]) > 1e-4  # the walkers differ
print("SHARDED_ROLLOUT_OK")
"""


def test_rollout_sharded_over_two_devices_equals_one_walker_at_a_time():
  """Walkers sharded over 2 forced host devices give each walker's own unsharded rollout."""
  import os
  import subprocess
  import sys

  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
  res = subprocess.run(
    [sys.executable, "-c", SHARDED_SCRIPT], capture_output=True, text=True, env=env, timeout=600
  )
  assert res.returncode == 0, res.stderr[-3000:]
  assert "SHARDED_ROLLOUT_OK" in res.stdout
