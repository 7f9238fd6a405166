"""The shape-control task as a ``brax.envs.Env`` for brax's PPO trainer.

Each episode starts at a settled shape and aims at another, both drawn from a pool of
equilibria made by the task suites' generator (:func:`dlom_jax.control.tasks.draw_equilibria`)
under a seed of its own, so the evaluation suites stay held out; like the suites' tasks,
the pairs are those the gripper can travel within ``tasks.max_travel_steps``. The observation is
goal-conditioned, [keypoints (2K), target keypoints (2K), wrench (3, optional)]
(:func:`dlom_jax.control.strategies.policy_observation`); the action in [-1, 1]^3 is
scaled to ±u_max; the reward is the negative keypoint RMSE to the target (m), as in the
paper. An unstable simulation ends the episode. brax's training wrappers add the
episode limit (200 steps) and the automatic resets.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State

from dlom_jax.control.closed_loop import shape_rmse
from dlom_jax.control.strategies import policy_observation
from dlom_jax.sim import DLOEnv


def observation_size(n_keypoints: int, include_wrench: bool,
                     clamped_keypoint: bool = True) -> int:
  """Length of :func:`policy_observation`'s vector."""
  return 4 * (n_keypoints - (0 if clamped_keypoint else 1)) + (3 if include_wrench else 0)


class ShapeControlEnv(Env):
  """Random (start, target) pairs from ``pool`` (arrays from ``draw_equilibria``).

  ``pairs`` (P, 2) lists the allowed (start, target) indices into the pool's usable
  (``ok``) equilibria; by default every ordered pair of distinct ones.
  """

  def __init__(self, sim: DLOEnv, pool: dict, *, include_wrench: bool = True,
               clamped_keypoint: bool = True, known_clamp: bool = False,
               success_tol: float = 0.01,
               pairs: np.ndarray | None = None):
    ok = np.asarray(pool["ok"], bool)
    n = int(ok.sum())
    if n < 2:
      raise ValueError(f"the task pool has {n} usable equilibria; need at least 2")
    if pairs is None:
      pairs = np.argwhere(~np.eye(n, dtype=bool))
    pairs = np.asarray(pairs)
    if pairs.ndim != 2 or pairs.shape[1] != 2 or not len(pairs):
      raise ValueError(f"pairs of shape {pairs.shape}: expected (P >= 1, 2) pool indices")
    if pairs.min() < 0 or pairs.max() >= n or (pairs[:, 0] == pairs[:, 1]).any():
      raise ValueError(f"pairs must index two different ones of the {n} usable equilibria")
    self.sim = sim
    self.pool = {k: jnp.asarray(np.asarray(pool[k])[ok])
                 for k in ("qpos", "qvel", "ee_pose", "keypoints", "wrench")}
    self.pairs = jnp.asarray(pairs, jnp.int32)
    self.include_wrench = include_wrench
    self.clamped_keypoint = clamped_keypoint
    self.known_clamp = known_clamp
    self.success_tol = success_tol
    self.u_max = jnp.asarray(sim.cfg.u_max, jnp.float32)

  def _obs(self, sim_state, target):
    return policy_observation(sim_state, target, self.include_wrench, self.clamped_keypoint,
                              self.known_clamp)

  def reset(self, rng: jax.Array) -> State:
    i, j = self.pairs[jax.random.randint(rng, (), 0, self.pairs.shape[0])]
    p = jax.tree_util.tree_map(lambda x: x[i], self.pool)
    sim = self.sim.state_from(p["qpos"], p["qvel"], p["ee_pose"], p["keypoints"], p["wrench"])
    target = self.pool["keypoints"][j]
    rmse = shape_rmse(sim.keypoints, target)
    zero = jnp.zeros(())
    return State(pipeline_state=sim, obs=self._obs(sim, target), reward=zero, done=zero,
                 metrics={"rmse": rmse, "success": zero}, info={"target": target})

  def step(self, state: State, action: jax.Array) -> State:
    u = jnp.clip(action, -1.0, 1.0) * self.u_max
    sim = self.sim.step(state.pipeline_state, u)
    target = state.info["target"]
    rmse = shape_rmse(sim.keypoints, target)
    unstable = sim.unstable
    obs = jnp.where(unstable, 0.0, self._obs(sim, target))  # keep the learner finite
    reward = jnp.where(unstable, -1.0, -rmse)
    return state.replace(pipeline_state=sim, obs=obs, reward=reward,
                         done=unstable.astype(jnp.float32),
                         metrics={**state.metrics, "rmse": jnp.where(unstable, 1.0, rmse),
                                  "success": (rmse < self.success_tol).astype(jnp.float32)})

  @property
  def observation_size(self) -> int:
    return observation_size(self.sim.cfg.n_keypoints, self.include_wrench,
                            self.clamped_keypoint)

  @property
  def action_size(self) -> int:
    return 3

  @property
  def backend(self) -> str:
    return "mjx"
