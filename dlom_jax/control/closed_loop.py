"""The closed loop: gradient MPC on the learned model, executed in the MJX simulator.

One episode is a ``lax.scan`` over control steps. Each step measures the state,
optimises the remaining action sequence toward the current waypoint
(:func:`dlom_jax.control.mpc.optimise_actions`), executes the first action in the
simulator, warm-starts the rest, and moves to the next waypoint once the shape is
within ``switch_tol`` of this one or after ``steps_per_waypoint`` steps. Position-only
MPC is the same loop with a single waypoint, the target, and one long horizon.

Hyperparameters are arrays, so ``jax.vmap(run, in_axes=...)`` maps an episode over
tasks and hyperparameter grids in one program.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dlom_jax.control.mpc import optimise_actions, warm_start
from dlom_jax.models.dynamics import DynamicsModel
from dlom_jax.sim import DLOEnv
from dlom_jax.sim.env import State


@struct.dataclass
class Hyper:
  """Traced MPC settings (each may carry a leading axis for vmap)."""

  learning_rate: jax.Array  # ()
  grad_steps: jax.Array  # () int32, at most the episode's max_grad_steps
  # () int32: the time limit of each waypoint, which is also the MPC's shrinking
  # horizon; on the last waypoint a new horizon of this length starts when one runs out.
  steps_per_waypoint: jax.Array
  switch_tol: jax.Array  # () m, RMSE to the waypoint that moves on to the next
  n_waypoints: jax.Array  # () int32, waypoints in use (the last is the target)
  # () in [0, 1]: the planner's end-point correction of F2PT (planner.plan_waypoints);
  # read when the waypoints are planned, not by the loop.
  anchor: jax.Array | float = 0.0


def shape_rmse(keypoints: jax.Array, target: jax.Array) -> jax.Array:
  """Root mean square keypoint distance (m) between two shapes (K, 2)."""
  return jnp.sqrt(jnp.mean(jnp.sum(jnp.square(keypoints - target), axis=-1)))


def tension_guard(u: jax.Array, ee_pose: jax.Array, wrench: jax.Array,
                  max_tension: float) -> jax.Array:
  """The command ``u`` (3,) without its translation away from the clamp while the rod is taut.

  The rod cannot stretch. Pulled past its reach, which depends on the end angle as well as
  on the distance (so the workspace radius does not bound it), it tears its weld to the
  gripper and the simulation fails. The clamp's force rises by orders of magnitude first
  (0.02 N is the 99th percentile of the paper preset's data), so above ``max_tension`` (N)
  the gripper may still move sideways and inward and turn, but not outward.
  """
  radial = ee_pose[:2] / jnp.maximum(jnp.linalg.norm(ee_pose[:2]), 1e-12)
  outward = jnp.dot(u[:2], radial)
  taut = jnp.linalg.norm(wrench[:2]) > max_tension
  xy = jnp.where(taut & (outward > 0), u[:2] - outward * radial, u[:2])
  return jnp.concatenate([xy, u[2:]])


def run_episode(env: DLOEnv, model: DynamicsModel, params: Any, start: State,
                waypoints: jax.Array, hyper: Hyper, *, n_steps: int, max_horizon: int,
                max_grad_steps: int, optimizer: str = "sgd", max_tension: float = 0.0) -> dict:
  """Runs ``n_steps`` control steps from ``start`` through ``waypoints`` (W, K, 2).

  Waypoint ``hyper.n_waypoints - 1`` is the target (and so are any after it). Returns
  per-step arrays: ``rmse`` (T,) to the target, ``keypoints`` (T, K, 2), ``actions``
  (T, 3) as applied, ``waypoint`` (T,) in use during the step, ``predicted`` (T,) the
  model's final shape error (m²) for the optimised sequence, and ``unstable``, the
  simulator's flag at the end. ``max_tension`` > 0 turns on :func:`tension_guard`.
  """
  carry = episode_init(model, start, max_horizon)
  carry, out = episode_segment(env, model, params, carry, waypoints, hyper, n_steps=n_steps,
                               max_horizon=max_horizon, max_grad_steps=max_grad_steps,
                               optimizer=optimizer, max_tension=max_tension)
  out["unstable"] = carry[0].unstable
  return out


def episode_init(model: DynamicsModel, start: State, max_horizon: int) -> tuple:
  """The closed loop's carry at the start: (sim, history, past actions, action
  sequence, waypoint index, steps on this waypoint). The rod is at rest."""
  h = model.history
  history = jnp.repeat(start.keypoints[None], h, axis=0)
  return (start, history, jnp.zeros((h - 1, 3)), jnp.zeros((max_horizon, 3)),
          jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def episode_segment(env: DLOEnv, model: DynamicsModel, params: Any, carry: tuple,
                    waypoints: jax.Array, hyper: Hyper, *, n_steps: int, max_horizon: int,
                    max_grad_steps: int, optimizer: str = "sgd",
                    max_tension: float = 0.0) -> tuple[tuple, dict]:
  """``n_steps`` more control steps from ``carry``; returns (carry, per-step arrays).

  Splitting an episode into segments changes nothing in it; it lets a long run
  report progress and save its carry between segments (see run_episode's outputs).
  """
  u_max = jnp.asarray(env.cfg.u_max)
  last = hyper.n_waypoints - 1
  target = waypoints[last]

  def step(carry, _):
    sim, history, past, actions, way, on_way = carry
    goal = waypoints[way]
    horizon = jnp.clip(hyper.steps_per_waypoint - on_way, 1, max_horizon)
    actions, predicted = optimise_actions(
        model, params, history, past, sim.ee_pose, actions, goal, horizon, hyper.learning_rate,
        hyper.grad_steps, u_max, max_grad_steps, optimizer)
    u = actions[0] if not max_tension else tension_guard(actions[0], sim.ee_pose, sim.wrench,
                                                           max_tension)
    sim = env.step(sim, u)
    history = jnp.concatenate([history[1:], sim.keypoints[None]])
    past = jnp.concatenate([past[1:], sim.applied_u[None]])
    timed_out = on_way + 1 >= hyper.steps_per_waypoint
    switch = ((shape_rmse(sim.keypoints, goal) < hyper.switch_tol) | timed_out) & (way < last)
    renew = timed_out & (way >= last)  # the target's horizon ran out: start another
    way_next = jnp.where(switch, way + 1, way)
    on_next = jnp.where(switch | renew, 0, on_way + 1)
    # A new waypoint starts from a fresh sequence; otherwise warm-start the rest.
    actions = jnp.where(switch, jnp.zeros_like(actions), warm_start(actions))
    out = {"rmse": shape_rmse(sim.keypoints, target), "keypoints": sim.keypoints,
           "actions": sim.applied_u, "waypoint": way, "predicted": predicted}
    return (sim, history, past, actions, way_next, on_next), out

  return jax.lax.scan(step, carry, None, length=n_steps)
