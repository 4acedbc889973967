"""Sharding a batch over devices: results equal the unsharded run (4 forced CPU devices)."""

import os
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax import parallel

SCRIPT = textwrap.dedent("""
  import os
  os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
  import jax, jax.numpy as jnp, numpy as np
  jax.config.update("jax_enable_x64", True)  # float64: equal to 1e-9, not just to rounding
  from mpipjax import enkf, parallel, synthetic
  from mpipjax.basis import BasisConfig
  from mpipjax.primitives import FitConfig, fit
  assert len(jax.devices()) == 4, jax.devices()
  model = fit(synthetic.cyclic_demos(12), FitConfig(basis=BasisConfig("vonmises", 6)))
  params = enkf.default_params(model)
  obs = jnp.asarray(synthetic.stream(1, seed=2)[0][:20])
  mask = jnp.zeros(obs.shape, bool).at[:, :4].set(True)
  s0 = enkf.init(model, enkf.FilterConfig(), params, jax.random.PRNGKey(0))
  def run(key, scale):
    p = params._replace(noise_scale=scale)
    return enkf.filter(model, p, s0, obs, mask, key)[0].ensemble
  keys = jax.random.split(jax.random.PRNGKey(1), 10)   # 10 walkers on 4 devices: padded to 12
  scales = jnp.linspace(0.5, 2.0, 10)
  ref = jax.jit(jax.vmap(run))(keys, scales)
  mesh = parallel.batch_mesh()
  out = parallel.sharded_vmap(run, mesh)(keys, scales)
  np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-9, atol=1e-9)
  padded, n = parallel.pad_batch((keys, scales), 4)
  placed = parallel.shard_batch(padded, mesh)
  assert len(placed[1].sharding.device_set) == 4 and n == 10
  print("SHARDED_OK", out.shape)
""")


def test_sharded_equals_unsharded_on_forced_host_devices():
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
  res = subprocess.run(
    [sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=300
  )
  assert res.returncode == 0, res.stderr[-3000:]
  assert "SHARDED_OK (10," in res.stdout


def test_one_device_is_plain_vmap_and_padding_repeats_last():
  f = parallel.sharded_vmap(lambda x, c: jnp.sin(x) * c, in_axes=(0, None))
  x = jnp.arange(5.0)
  np.testing.assert_allclose(f(x, 2.0), jnp.sin(x) * 2.0, rtol=1e-6)
  padded, n = parallel.pad_batch({"a": jnp.arange(5.0)}, 4)
  np.testing.assert_array_equal(padded["a"], [0, 1, 2, 3, 4, 4, 4, 4])
  assert n == 5


def test_bad_batches():
  with pytest.raises(ValueError, match="same leading"):
    parallel.batch_size((jnp.zeros(3), jnp.zeros(4)))
  with pytest.raises(ValueError, match="at least one argument"):
    parallel.sharded_vmap(lambda x: x, in_axes=(None,))(1.0)
