"""Shrinking-horizon gradient MPC through a learned dynamics model (paper, Algorithm 1).

At each control step the action sequence over the remaining horizon is improved by
``n_steps`` gradient steps on the squared shape error at the end of the horizon,
``|X̂_T - X^d|²``, through ``model.rollout`` (``lax.scan``), each followed by a
projection onto |u| <= u_max per component. The action buffer has a fixed length
(the longest horizon) and the live horizon is a traced integer, so one compiled
program serves every step of a shrinking horizon and every horizon of a sweep.
Learning rate, step count and horizon are traced too: ``jax.vmap`` with ``in_axes``
maps the solver over hyperparameter grids as well as tasks.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from dlom_jax.models.dynamics import DynamicsModel

OPTIMIZERS = {"sgd": optax.sgd, "adam": optax.adam, "momentum": lambda lr: optax.sgd(lr, 0.9)}


def shape_error(model: DynamicsModel, params: Any, history: jax.Array, past_actions: jax.Array,
                ee_pose: jax.Array, actions: jax.Array, target: jax.Array,
                horizon: jax.Array, remat: bool = True) -> jax.Array:
  """|X̂_horizon - X^d|² after the first ``horizon`` of ``actions`` (T_max, 3).

  Actions after the horizon do not reach the state it reads, so their gradient is zero.
  """
  traj = model.rollout(params, history, past_actions, ee_pose, actions, remat=remat)
  final = jax.lax.dynamic_index_in_dim(traj, horizon - 1, keepdims=False)
  return jnp.sum(jnp.square(final - target))


def _projected_solver(model: DynamicsModel, params: Any, history: jax.Array,
                      past_actions: jax.Array, ee_pose: jax.Array, target: jax.Array,
                      horizon: jax.Array, learning_rate: jax.Array, u_max: jax.Array,
                      optimizer: str, remat: bool):
  """(optax optimizer, update) where update(u, state) -> (u', state', loss at u) is one
  gradient step on the shape error followed by the projection onto |u| <= u_max."""
  if optimizer not in OPTIMIZERS:
    raise ValueError(f"optimizer {optimizer!r}: choose one of {sorted(OPTIMIZERS)}")
  opt = OPTIMIZERS[optimizer](learning_rate)
  loss_and_grad = jax.value_and_grad(
      lambda u: shape_error(model, params, history, past_actions, ee_pose, u, target, horizon,
                            remat))

  def update(u, state):
    loss, grad = loss_and_grad(u)
    updates, state = opt.update(grad, state, u)
    return jnp.clip(optax.apply_updates(u, updates), -u_max, u_max), state, loss

  return opt, update


def optimise_actions(model: DynamicsModel, params: Any, history: jax.Array,
                     past_actions: jax.Array, ee_pose: jax.Array, actions: jax.Array,
                     target: jax.Array, horizon: jax.Array, learning_rate: jax.Array,
                     n_steps: jax.Array, u_max: jax.Array, max_steps: int,
                     optimizer: str = "sgd", remat: bool = True) -> tuple[jax.Array, jax.Array]:
  """Improves ``actions`` (T_max, 3) by ``n_steps`` (<= max_steps) projected gradient steps.

  Returns (actions, the shape error before the last update). ``optimizer`` names an
  optax optimizer in OPTIMIZERS; the paper uses SGD. ``remat``: see
  :meth:`DynamicsModel.rollout` (off trades memory for a faster solve of few tasks).
  """
  opt, update = _projected_solver(model, params, history, past_actions, ee_pose, target,
                                  horizon, learning_rate, u_max, optimizer, remat)

  def body(i, carry):
    u, state, _ = carry
    new_u, new_state, loss = update(u, state)
    live = i < n_steps  # steps past n_steps leave everything as it is
    u = jnp.where(live, new_u, u)
    state = jax.tree_util.tree_map(lambda a, b: jnp.where(live, a, b), new_state, state)
    return u, state, jnp.where(live, loss, carry[2])

  actions = jnp.clip(actions, -u_max, u_max)
  init = (actions, opt.init(actions), jnp.asarray(jnp.inf, actions.dtype))
  actions, _, loss = jax.lax.fori_loop(0, max_steps, body, init)
  return actions, loss


def plan_errors(model: DynamicsModel, params: Any, history: jax.Array, past_actions: jax.Array,
                ee_pose: jax.Array, actions: jax.Array, target: jax.Array, horizon: jax.Array,
                learning_rate: jax.Array, n_steps: int, u_max: jax.Array,
                optimizer: str = "sgd", remat: bool = True) -> jax.Array:
  """The shape error (m²) of the plan before each of ``n_steps`` steps of
  :func:`optimise_actions`'s solve and after the last: (n_steps + 1,). Shows how far
  more gradient steps, or another optimizer, would take one control step's plan."""
  opt, update = _projected_solver(model, params, history, past_actions, ee_pose, target,
                                  horizon, learning_rate, u_max, optimizer, remat)

  def body(carry, _):
    u, state, loss = update(*carry)
    return (u, state), loss

  actions = jnp.clip(actions, -u_max, u_max)
  (actions, _), losses = jax.lax.scan(body, (actions, opt.init(actions)), None, length=n_steps)
  final = shape_error(model, params, history, past_actions, ee_pose, actions, target, horizon,
                      remat)
  return jnp.concatenate([losses, final[None]])


def model_loop(model: DynamicsModel, params: Any, history: jax.Array, past_actions: jax.Array,
               ee_pose: jax.Array, actions: jax.Array, target: jax.Array, horizon: int,
               learning_rate: jax.Array, n_steps: int, u_max: jax.Array, n_control: int,
               optimizer: str = "sgd", remat: bool = True) -> jax.Array:
  """The MPC's loop with the learned model as the plant: the shape error (m²) after each
  of ``n_control`` control steps, (n_control,).

  Each control step solves with :func:`optimise_actions` (``n_steps`` gradient steps,
  the horizon shrinking from ``horizon`` to 1 and starting again), executes the first
  action in the model and warm-starts the rest, as the closed loop does in the simulator.
  The first control step has the full ``horizon``, wherever the given state was in its
  own. With no model error left, whatever stalls here is the optimisation's.
  """
  def control_step(carry, t):
    plant, acts = carry
    h = horizon - t % horizon
    acts, _ = optimise_actions(model, params, *plant, acts, target, h, learning_rate,
                               n_steps, u_max, n_steps, optimizer, remat)
    plant, nxt = model.advance(params, plant, acts[0])
    return (plant, warm_start(acts)), jnp.sum(jnp.square(nxt - target))

  actions = jnp.clip(actions, -u_max, u_max)
  _, errors = jax.lax.scan(control_step, ((history, past_actions, ee_pose), actions),
                           jnp.arange(n_control))
  return errors


def warm_start(actions: jax.Array) -> jax.Array:
  """The rest of the sequence for the next control step: shift by one, pad with zeros."""
  return jnp.concatenate([actions[1:], jnp.zeros_like(actions[:1])])
