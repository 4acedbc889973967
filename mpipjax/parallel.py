"""Spreading a batch (walkers, filters, sweep settings) over every visible device.

The batch axis is the leading axis of every leaf. It is padded to a multiple of the device count
(padding repeats the last element, so no NaN or garbage enters the computation) and placed with a
`NamedSharding` over a one-axis mesh named "batch"; `jit` then runs each device's share, and the
padding is dropped from the result. On one device this is a plain `jit(vmap(fn))`.

On CPU, several host devices can be forced for tests with
`XLA_FLAGS=--xla_force_host_platform_device_count=N` (set before JAX is imported).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "batch"


def batch_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
  """A one-axis mesh ("batch") over `devices` (default: all visible devices)."""
  devices = list(jax.devices() if devices is None else devices)
  if not devices:
    raise ValueError("devices: need at least one device")
  return Mesh(np.array(devices), (AXIS,))


def batch_size(tree) -> int:
  sizes = {np.shape(x)[0] for x in jax.tree_util.tree_leaves(tree) if np.ndim(x) > 0}
  if len(sizes) != 1:
    raise ValueError(f"batch: every leaf needs the same leading (batch) size, got {sorted(sizes)}")
  return sizes.pop()


def pad_to(tree, size: int):
  """Pad the leading axis of every leaf to `size` by repeating the last element (NumPy leaves
  stay NumPy, others become JAX arrays); a batch already of `size` is returned as it is."""
  n = batch_size(tree)
  if n > size:
    raise ValueError(f"batch: {n} elements exceed the padded size {size}")
  if n == size:
    return tree

  def _pad(x):
    xp = np if isinstance(x, np.ndarray) else jnp
    x = xp.asarray(x)
    return xp.concatenate([x, xp.repeat(x[-1:], size - n, axis=0)], axis=0)

  return jax.tree_util.tree_map(_pad, tree)


def pad_batch(tree, multiple: int):
  """Pad the leading axis to a multiple of `multiple` by repeating the last element."""
  n = batch_size(tree)
  if n % multiple == 0:
    return tree, n
  return pad_to(jax.tree_util.tree_map(jnp.asarray, tree), n + (-n) % multiple), n


def shard_batch(tree, mesh: Mesh):
  """Place a (padded) batched pytree with its leading axis split over the mesh."""
  sharding = NamedSharding(mesh, PartitionSpec(AXIS))
  return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), tree)


def place_batch(tree, mesh: Mesh, size: int):
  """Place leaves with a leading axis of `size` split over the mesh and the others replicated
  (explicit shardings also keep a compiled program's cache key fixed between calls)."""
  batched = NamedSharding(mesh, PartitionSpec(AXIS))
  replicated = NamedSharding(mesh, PartitionSpec())

  def put(x):
    big = np.ndim(x) > 0 and np.shape(x)[0] == size
    return jax.device_put(x, batched if big else replicated)

  return jax.tree_util.tree_map(put, tree)


def sharded_vmap(fn: Callable, mesh: Mesh | None = None, in_axes=0) -> Callable:
  """`jit(vmap(fn))` with the batch split over `mesh`'s devices; pads and unpads the batch.

  Args:
    fn: a function of one example.
    mesh: the device mesh (default: all visible devices).
    in_axes: as for `vmap`; arguments with `None` are broadcast (replicated), the others are
      batched along axis 0 and sharded.

  Returns:
    A function of batched arguments returning batched results (leading axis = batch).
  """
  mesh = batch_mesh() if mesh is None else mesh
  n_dev = mesh.devices.size
  batched = jax.jit(jax.vmap(fn, in_axes=in_axes))
  replicated = NamedSharding(mesh, PartitionSpec())

  def run(*args):
    axes = in_axes if isinstance(in_axes, (tuple, list)) else (in_axes,) * len(args)
    if len(axes) != len(args):
      raise ValueError(f"in_axes: expected {len(args)} entries, got {len(axes)}")
    mapped = [a for a, ax in zip(args, axes) if ax is not None]
    if not mapped:
      raise ValueError("in_axes: at least one argument must be batched")
    n = batch_size(mapped)
    placed = []
    for a, ax in zip(args, axes):
      if ax is None:
        placed.append(jax.tree_util.tree_map(lambda x: jax.device_put(x, replicated), a))
      else:
        if ax != 0:
          raise ValueError("in_axes: only 0 or None are supported")
        padded, _ = pad_batch(a, n_dev)
        placed.append(shard_batch(padded, mesh))
    out = batched(*placed)
    return jax.tree_util.tree_map(lambda x: x[:n], out)

  return run
