"""The hybrid strategy's state-trajectory planner (paper, Method: State Trajectory Planning).

1. The target shape goes to force space through P2FT.
2. Waypoints are placed by linear interpolation between the measured wrench and that
   target wrench.
3. F2PT maps them back to shapes. The last waypoint is the target shape itself, so
   the controller always finishes on the real goal, not on F2PT's image of it.

``anchor`` (ours, off in the paper's planner) corrects F2PT's error where it is known:
at the two ends, F2PT's image of the measured wrench is not the measured shape and its
image of the target wrench is not the target. Each waypoint gets the linear
interpolation of those two residuals, so the waypoints run from the measured shape to
the target instead of from F2PT's images of them. Without it, a small task whose start
is already within F2PT's error of the target (F2PT is off by ~30 mm on the paper
preset) is first pulled toward waypoints that are farther from the goal than the start.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from dlom_jax.models.representation import RepresentationModel


def _fractions(n: int | jax.Array, size: int, dtype) -> jax.Array:
  """(size, 1): k/n for waypoint k = 1..size, held at 1 past the n-th."""
  return jnp.minimum(jnp.arange(1, size + 1), n).astype(dtype)[:, None] / n


def force_waypoints(wrench: jax.Array, target_wrench: jax.Array, n: int | jax.Array,
                    max_waypoints: int | None = None) -> jax.Array:
  """Wrenches evenly spaced from ``wrench`` (excluded) to ``target_wrench`` (3,).

  Returns (n, 3); with ``max_waypoints`` it returns (max_waypoints, 3) for a count ``n``
  that may be traced (a sweep axis), the entries past the n-th repeating the target.
  """
  size = n if max_waypoints is None else max_waypoints
  return wrench + _fractions(n, size, wrench.dtype) * (target_wrench - wrench)


def plan_waypoints(p2ft: RepresentationModel, p2ft_params: Any, f2pt: RepresentationModel,
                   f2pt_params: Any, target: jax.Array, wrench: jax.Array,
                   n_waypoints: int | jax.Array, max_waypoints: int | None = None,
                   start: jax.Array | None = None, anchor: float | jax.Array = 0.0) -> jax.Array:
  """(n_waypoints, K, 2) shape waypoints from the current wrench (3,) to ``target`` (K, 2).

  With ``max_waypoints`` the result is (max_waypoints, K, 2) and the waypoints from the
  n-th on are all the target (see :func:`force_waypoints`). With the measured shape
  ``start`` (K, 2), ``anchor`` in [0, 1] (may be traced) blends in the end-point
  correction of F2PT's error described above; 0 is the paper's planner. Pure, so it
  jits and vmaps over tasks, waypoint counts and anchors.
  """
  k = target.shape[-2]
  target_wrench = p2ft.predict(p2ft_params, target.reshape(-1))
  forces = force_waypoints(wrench, target_wrench, n_waypoints, max_waypoints)
  size = forces.shape[0]
  shapes = f2pt.predict(f2pt_params, forces).reshape(size, k, 2)
  if start is not None:
    ends = f2pt.predict(f2pt_params, jnp.stack([wrench, target_wrench])).reshape(2, k, 2)
    frac = _fractions(n_waypoints, size, shapes.dtype)[:, :, None]
    shapes = shapes + anchor * ((1 - frac) * (start - ends[0]) + frac * (target - ends[1]))
  last = jnp.arange(size)[:, None, None] >= n_waypoints - 1
  return jnp.where(last, target, shapes)
