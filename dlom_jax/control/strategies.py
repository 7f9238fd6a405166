"""Shape-control strategies by name, and the one program that runs them over task batches.

* ``hybrid``: the paper's hybrid force-position strategy. P2FT maps the target to a
  wrench, waypoints are interpolated in force space from the sensed wrench and F2PT
  maps them back to shapes (:func:`dlom_jax.control.planner.plan_waypoints`); the
  gradient MPC tracks them in turn, ``steps_per_waypoint`` steps each at most.
* ``p_mpc``: position-only MPC. The target is the only waypoint and the horizon is
  ``p_mpc_horizon`` (200 steps) from the start, shrinking.

Both are the same closed loop (:func:`dlom_jax.control.closed_loop.run_episode`) under
different :class:`Setting` rows, so :func:`episodes_program` runs any mix of strategies
and hyperparameter settings over a batch of tasks as one jitted program, vmapped over
settings and over tasks through ``in_axes``. A learned policy (the PPO baseline) plugs
in through :func:`run_policy_episode`, which returns the same per-step arrays.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax.config import ControlConfig
from dlom_jax.control.closed_loop import Hyper, run_episode, shape_rmse
from dlom_jax.control.planner import plan_waypoints
from dlom_jax.models.dynamics import DynamicsModel
from dlom_jax.models.representation import RepresentationModel
from dlom_jax.sim import DLOEnv
from dlom_jax.sim.env import State


@dataclasses.dataclass(frozen=True)
class Setting:
  """One row of MPC hyperparameters (host-side); see :class:`Hyper`."""

  label: str
  learning_rate: float
  grad_steps: int
  n_waypoints: int
  steps_per_waypoint: int
  switch_tol: float


def strategy_setting(name: str, cc: ControlConfig) -> Setting:
  """The named strategy's setting under ``cc`` (hybrid or p_mpc)."""
  if name == "hybrid":
    return Setting(name, cc.learning_rate, cc.grad_steps, cc.n_waypoints, cc.steps_per_waypoint,
                   cc.switch_tol)
  if name == "p_mpc":
    return Setting(name, cc.learning_rate, cc.grad_steps, 1, cc.p_mpc_horizon, 0.0)
  raise ValueError(f"strategy {name!r}: choose one of ('hybrid', 'p_mpc'); learned policies "
                   "run through run_policy_episode")


def stack_settings(settings: list[Setting]) -> Hyper:
  """The settings as one Hyper with a leading axis (S,)."""
  return Hyper(
      learning_rate=jnp.asarray([s.learning_rate for s in settings], jnp.float32),
      grad_steps=jnp.asarray([s.grad_steps for s in settings], jnp.int32),
      steps_per_waypoint=jnp.asarray([s.steps_per_waypoint for s in settings], jnp.int32),
      switch_tol=jnp.asarray([s.switch_tol for s in settings], jnp.float32),
      n_waypoints=jnp.asarray([s.n_waypoints for s in settings], jnp.int32))


@dataclasses.dataclass(frozen=True)
class Models:
  """The learned models a strategy needs, with their parameters."""

  dynamics: DynamicsModel
  dynamics_params: Any
  p2ft: RepresentationModel
  p2ft_params: Any
  f2pt: RepresentationModel
  f2pt_params: Any


def episodes_program(env: DLOEnv, models: Models, settings: list[Setting], *, n_steps: int,
                     optimizer: str = "sgd") -> Callable:
  """Jitted ``run(starts, targets, hyper) -> out`` over S settings and B tasks.

  ``starts``: a State with a leading (B,) axis, ``targets`` (B, K, 2), ``hyper`` from
  :func:`stack_settings`. Every array of ``out`` (see ``run_episode``) gains leading
  axes (S, B), plus ``waypoints`` (S, B, W, K, 2). The static sizes (longest horizon,
  most gradient steps and waypoints) are the maxima over ``settings``.
  """
  max_horizon = max(s.steps_per_waypoint for s in settings)
  max_steps = max(s.grad_steps for s in settings)
  max_way = max(s.n_waypoints for s in settings)

  def episode(start: State, target: jax.Array, hyper: Hyper) -> dict:
    way = plan_waypoints(models.p2ft, models.p2ft_params, models.f2pt, models.f2pt_params,
                         target, start.wrench, hyper.n_waypoints, max_way)
    out = run_episode(env, models.dynamics, models.dynamics_params, start, way, hyper,
                      n_steps=n_steps, max_horizon=max_horizon, max_grad_steps=max_steps,
                      optimizer=optimizer)
    out["waypoints"] = way
    return out

  over_tasks = jax.vmap(episode, in_axes=(0, 0, None))
  return jax.jit(jax.vmap(over_tasks, in_axes=(None, None, 0)))


def run_policy_episode(env: DLOEnv, policy: Callable[[jax.Array], jax.Array], start: State,
                       target: jax.Array, n_steps: int) -> dict:
  """A learned policy's episode with the same outputs as the MPC's ``run_episode``.

  ``policy(observation) -> u`` (3,) sees the current and the target keypoints and the
  wrench, flattened: [keypoints (2K), target (2K), wrench (3)].
  """
  def step(sim, _):
    obs = jnp.concatenate([sim.keypoints.reshape(-1), target.reshape(-1), sim.wrench])
    sim = env.step(sim, policy(obs))
    out = {"rmse": shape_rmse(sim.keypoints, target), "keypoints": sim.keypoints,
           "actions": sim.applied_u}
    return sim, out

  final, out = jax.lax.scan(step, start, None, length=n_steps)
  out["unstable"] = final.unstable
  return out


def to_numpy(tree: Any) -> Any:
  return jax.tree_util.tree_map(np.asarray, tree)
