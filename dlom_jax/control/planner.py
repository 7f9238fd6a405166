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

``feasible`` (ours, off in the paper's planner) repairs a path with waypoints the gripper
cannot hold. Linear interpolation in force space can cross wrenches whose equilibrium
puts the grasped end outside the workspace, crosses itself or is unstable (8% of the
committed suites' interior waypoints, by the exact map). Such a waypoint is dropped:
its place (and its time) goes to the next feasible one, ultimately the target. Dropping
keeps every remaining waypoint on the same force-space path, and needs no search for a
replacement that a learned map could not verify (:func:`waypoint_feasibility` says what
each planner can check).

``fallback`` (ours, off in the paper's planner) gives up a path instead of repairing it:
when the exact map finds one of its interior wrenches infeasible (:func:`path_infeasible`),
the path leaves the equilibria the gripper can hold, so no chain of held shapes leads
along it. The rod must then pass through shapes that only motion reaches, which is what
position-only MPC over a long horizon plans with the dynamics model; the episode runs that
instead (:func:`dlom_jax.control.strategies.episodes_program`).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

from dlom_jax.config import SimConfig
from dlom_jax.sim import statics

# The planners' representation maps: the paper's P2FT/F2PT trained on moving rods, the
# pair trained on static equilibria, and the exact static map (an oracle).
PLANNERS = ("moving", "static", "exact")


def _check_count(n: int | jax.Array, size: int | None = None) -> None:
  """Refuses a concrete waypoint count below 1 (it would divide by zero) or above ``size``,
  the waypoints the path holds (the path would end short of the target)."""
  try:
    n = int(n)
  except (jax.errors.ConcretizationTypeError, TypeError):
    return  # traced: the settings that fill it are validated on the host
  if n < 1:
    raise ValueError(f"n_waypoints={n}: need at least one waypoint (the target)")
  if size is not None and n > size:
    raise ValueError(f"n_waypoints={n}: the path holds {size} waypoints (max_waypoints), so "
                     "it would end short of the target")


def _fractions(n: int | jax.Array, size: int, dtype) -> jax.Array:
  """(size, 1): k/n for waypoint k = 1..size, held at 1 past the n-th."""
  _check_count(n, size)
  return jnp.minimum(jnp.arange(1, size + 1), n).astype(dtype)[:, None] / n


def force_waypoints(wrench: jax.Array, target_wrench: jax.Array, n: int | jax.Array,
                    max_waypoints: int | None = None) -> jax.Array:
  """Wrenches evenly spaced from ``wrench`` (excluded) to ``target_wrench`` (3,).

  Returns (n, 3); with ``max_waypoints`` it returns (max_waypoints, 3) for a count ``n``
  that may be traced (a sweep axis), the entries past the n-th repeating the target.
  """
  size = n if max_waypoints is None else max_waypoints
  return wrench + _fractions(n, size, wrench.dtype) * (target_wrench - wrench)


def path_infeasible(sim: SimConfig, wrench: jax.Array, target_wrench: jax.Array,
                    n: int | jax.Array, max_waypoints: int | None = None) -> jax.Array:
  """() bool: whether the exact map finds an interior wrench of the linear force path from
  ``wrench`` (3,) to ``target_wrench`` (3,) in ``n`` waypoints infeasible
  (:func:`dlom_jax.sim.statics.check_wrench`); the target itself is not checked."""
  forces = force_waypoints(wrench, target_wrench, n, max_waypoints)
  interior = jnp.arange(forces.shape[0]) < n - 1
  return jnp.any(interior & ~statics.check_wrench(sim, forces).feasible)


def waypoint_feasibility(sim: SimConfig, planner: str, wrenches: jax.Array,
                         shapes: jax.Array) -> jax.Array:
  """(W,) whether each planned waypoint can be held: wrenches (W, 3), their shapes (W, K, 2).

  The exact planner checks the equilibrium itself (:func:`dlom_jax.sim.statics.check_wrench`:
  workspace, end angle, self-crossing, stability). A learned planner can only check the
  shape its F2PT gives: the grasped end inside the workspace radius, no keypoint chord
  longer than the rod allows, no self-crossing of the keypoint polyline.
  """
  if planner == "exact":
    return statics.check_wrench(sim, wrenches).feasible
  from dlom_jax.sim.env import workspace_radius

  spacing = sim.length / (sim.n_keypoints - 1)
  chords = jnp.linalg.norm(jnp.diff(shapes, axis=-2), axis=-1)
  return ((jnp.linalg.norm(shapes[..., -1, :], axis=-1) <= workspace_radius(sim))
          & jnp.all(chords <= 1.05 * spacing, axis=-1) & ~statics.self_intersects(shapes))


def drop_infeasible(shapes: jax.Array, ok: jax.Array, n_waypoints: int | jax.Array) -> jax.Array:
  """``shapes`` (W, K, 2) with each infeasible waypoint before the target replaced by the
  next feasible one (the target, waypoint ``n_waypoints - 1``, is always kept)."""
  idx = jnp.arange(shapes.shape[0])
  keep = ok | (idx >= n_waypoints - 1)
  nxt = jax.lax.cummin(jnp.where(keep, idx, shapes.shape[0] - 1), reverse=True)
  return shapes[nxt]


def plan_waypoints(p2ft: Any, p2ft_params: Any, f2pt: Any, f2pt_params: Any, target: jax.Array,
                   wrench: jax.Array, n_waypoints: int | jax.Array,
                   max_waypoints: int | None = None, start: jax.Array | None = None,
                   anchor: float | jax.Array = 0.0,
                   feasible: Callable[[jax.Array, jax.Array], jax.Array] | None = None,
                   target_wrench: jax.Array | None = None) -> jax.Array:
  """(n_waypoints, K, 2) shape waypoints from the current wrench (3,) to ``target`` (K, 2).

  ``p2ft`` and ``f2pt`` are anything with ``predict(params, x)`` on flat keypoints and
  wrenches: the learned transformers or the exact map
  (:class:`dlom_jax.sim.statics.ExactRepresentation`). With ``max_waypoints`` the result
  is (max_waypoints, K, 2) and the waypoints from the n-th on are all the target (see
  :func:`force_waypoints`). With the measured shape ``start`` (K, 2), ``anchor`` in
  [0, 1] (may be traced) blends in the end-point correction of F2PT's error described
  above; 0 is the paper's planner. ``feasible(wrenches (W, 3), shapes (W, K, 2)) -> (W,)``
  turns on the repair (:func:`drop_infeasible`). ``target_wrench`` (3,): P2FT's at
  ``target``, for a caller that has it already. Pure, so it jits and vmaps over tasks,
  waypoint counts and anchors.
  """
  k = target.shape[-2]
  if target_wrench is None:
    target_wrench = p2ft.predict(p2ft_params, target.reshape(-1))
  forces = force_waypoints(wrench, target_wrench, n_waypoints, max_waypoints)
  size = forces.shape[0]
  shapes = f2pt.predict(f2pt_params, forces).reshape(size, k, 2)
  if start is not None:
    ends = f2pt.predict(f2pt_params, jnp.stack([wrench, target_wrench])).reshape(2, k, 2)
    frac = _fractions(n_waypoints, size, shapes.dtype)[:, :, None]
    shapes = shapes + anchor * ((1 - frac) * (start - ends[0]) + frac * (target - ends[1]))
  last = jnp.arange(size)[:, None, None] >= n_waypoints - 1
  shapes = jnp.where(last, target, shapes)
  if feasible is not None:
    shapes = drop_infeasible(shapes, feasible(forces, shapes), n_waypoints)
  return shapes
