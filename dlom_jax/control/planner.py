"""The hybrid strategy's state-trajectory planner (paper, Method: State Trajectory Planning).

1. The target shape goes to force space through P2FT.
2. Waypoints are placed by linear interpolation between the measured wrench and that
   target wrench.
3. F2PT maps them back to shapes. The last waypoint is the target shape itself, so
   the controller always finishes on the real goal, not on F2PT's image of it.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from dlom_jax.models.representation import RepresentationModel


def force_waypoints(wrench: jax.Array, target_wrench: jax.Array, n: int | jax.Array,
                    max_waypoints: int | None = None) -> jax.Array:
  """Wrenches evenly spaced from ``wrench`` (excluded) to ``target_wrench`` (3,).

  Returns (n, 3); with ``max_waypoints`` it returns (max_waypoints, 3) for a count ``n``
  that may be traced (a sweep axis), the entries past the n-th repeating the target.
  """
  size = n if max_waypoints is None else max_waypoints
  frac = jnp.minimum(jnp.arange(1, size + 1), n).astype(wrench.dtype)[:, None] / n
  return wrench + frac * (target_wrench - wrench)


def plan_waypoints(p2ft: RepresentationModel, p2ft_params: Any, f2pt: RepresentationModel,
                   f2pt_params: Any, target: jax.Array, wrench: jax.Array,
                   n_waypoints: int | jax.Array, max_waypoints: int | None = None) -> jax.Array:
  """(n_waypoints, K, 2) shape waypoints from the current wrench (3,) to ``target`` (K, 2).

  With ``max_waypoints`` the result is (max_waypoints, K, 2) and the waypoints from the
  n-th on are all the target (see :func:`force_waypoints`). Pure, so it jits and vmaps
  over tasks and waypoint counts.
  """
  k = target.shape[-2]
  target_wrench = p2ft.predict(p2ft_params, target.reshape(-1))
  forces = force_waypoints(wrench, target_wrench, n_waypoints, max_waypoints)
  size = forces.shape[0]
  shapes = f2pt.predict(f2pt_params, forces).reshape(size, k, 2)
  last = jnp.arange(size)[:, None, None] >= n_waypoints - 1
  return jnp.where(last, target, shapes)
