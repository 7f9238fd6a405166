"""The RL baseline: the shape-control task as a brax environment, trained with brax's PPO.

Needs the optional ``rl`` extra (``pip install -e '.[rl]'``, which adds brax).
"""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np


def _device_put_replicated(x, devices):
  # One copy per device along a new leading axis, each on its own device, as the removed
  # function did (brax reads back shard 0 and squeezes that axis): the drop-in from JAX's
  # pmap migration guide.
  mesh = jax.sharding.Mesh(np.asarray(devices), ("devices",))
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("devices"))
  return jax.tree_util.tree_map(
      lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)


@contextlib.contextmanager
def brax_compat():
  """While inside, ``jax.device_put_replicated`` exists for brax 0.14.2, which still calls
  it (JAX 0.10 removed it). Only brax's own calls run inside; the rest of the process never
  sees the patch, and a JAX that still has the function is left alone."""
  if hasattr(jax, "device_put_replicated"):
    yield
    return
  jax.device_put_replicated = _device_put_replicated
  try:
    yield
  finally:
    del jax.device_put_replicated
