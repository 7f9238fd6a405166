"""The RL baseline: the shape-control task as a brax environment, trained with brax's PPO.

Needs the optional ``rl`` extra (``pip install -e '.[rl]'``, which adds brax).
"""

import jax
import jax.numpy as jnp
import numpy as np

# brax 0.14.2 (the newest release) still calls jax.device_put_replicated, which JAX
# 0.10 removed. This is the drop-in from JAX's pmap migration guide: stack one copy per
# device, sharded over the devices.
if "device_put_replicated" not in vars(jax):
  try:
    jax.device_put_replicated  # noqa: B018 (present in older JAX)
  except AttributeError:
    def _device_put_replicated(x, devices):
      # One copy per device along a new leading axis, each on its own device, as the
      # removed function did (brax reads back shard 0 and squeezes that axis).
      mesh = jax.sharding.Mesh(np.asarray(devices), ("devices",))
      sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("devices"))
      return jax.tree_util.tree_map(
          lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)

    jax.device_put_replicated = _device_put_replicated
