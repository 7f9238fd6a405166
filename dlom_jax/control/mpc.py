"""Shrinking-horizon gradient MPC through a learned dynamics model (paper, Algorithm 1).

At each control step the action sequence over the remaining horizon is improved by
``n_steps`` gradient steps on the squared shape error at the end of the horizon,
``|X̂_T - X^d|²``, through ``model.rollout`` (``lax.scan``), each followed by a
projection onto |u| <= u_max per component. The action buffer has a fixed length
(the longest horizon) and the live horizon is a traced integer, so one compiled
program serves every step of a shrinking horizon and every horizon of a sweep.
Learning rate, step count, horizon and the choice among a static tuple of optimizers
are traced too: ``jax.vmap`` with ``in_axes`` maps the solver over hyperparameter grids
as well as tasks.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dlom_jax.models.dynamics import DynamicsModel

OPTIMIZERS = {"sgd": optax.sgd, "adam": optax.adam, "momentum": lambda lr: optax.sgd(lr, 0.9)}


def check_horizon(horizon: Any, buffer: int) -> None:
  """Refuses a concrete horizon longer than the action buffer (``buffer`` steps) or below 1.

  Under ``jit`` the horizon is traced and cannot be read; the programs that trace it size
  their buffers from the settings' longest horizon (``episodes_program``).
  """
  try:
    values = np.asarray(horizon)
  except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
    return
  if values.size and (values.max() > buffer or values.min() < 1):
    raise ValueError(f"horizon {values.tolist()}: the action buffer holds {buffer} steps; "
                     f"a horizon must lie in 1..{buffer} (it would otherwise be cut short "
                     "silently)")


def shape_error(model: DynamicsModel, params: Any, history: jax.Array, past_actions: jax.Array,
                ee_pose: jax.Array, actions: jax.Array, target: jax.Array,
                horizon: jax.Array, remat: bool = True) -> jax.Array:
  """|X̂_horizon - X^d|² after the first ``horizon`` of ``actions`` (T_max, 3).

  Actions after the horizon do not reach the state it reads, so their gradient is zero.
  """
  check_horizon(horizon, actions.shape[-2])
  traj = model.rollout(params, history, past_actions, ee_pose, actions, remat=remat)
  final = jax.lax.dynamic_index_in_dim(traj, horizon - 1, keepdims=False)
  return jnp.sum(jnp.square(final - target))


def _optimizer_names(optimizer: str | tuple[str, ...]) -> tuple[str, ...]:
  names = (optimizer,) if isinstance(optimizer, str) else tuple(optimizer)
  for name in names:
    if name not in OPTIMIZERS:
      raise ValueError(f"optimizer {name!r}: choose one of {sorted(OPTIMIZERS)}")
  if not names:
    raise ValueError("optimizer: need at least one")
  return names


def _projected_solver(model: DynamicsModel, params: Any, history: jax.Array,
                      past_actions: jax.Array, ee_pose: jax.Array, target: jax.Array,
                      horizon: jax.Array, learning_rate: jax.Array, u_max: jax.Array,
                      optimizer: str | tuple[str, ...], remat: bool, optimizer_index=0):
  """(init, update) where init(u) is the optimizer state and update(u, state) ->
  (u', state', loss at u) is one gradient step on the shape error followed by the
  projection onto |u| <= u_max.

  With several optimizers, every one's state advances on the same gradient and the
  traced ``optimizer_index`` picks whose step is taken: one gradient, a few elementwise
  updates, so settings with different optimizers share one program.
  """
  opts = [OPTIMIZERS[name](learning_rate) for name in _optimizer_names(optimizer)]
  loss_and_grad = jax.value_and_grad(
      lambda u: shape_error(model, params, history, past_actions, ee_pose, u, target, horizon,
                            remat))

  def init(u):
    return tuple(opt.init(u) for opt in opts)

  def update(u, states):
    loss, grad = loss_and_grad(u)
    steps, states = zip(*(opt.update(grad, s, u) for opt, s in zip(opts, states)))
    step = steps[0] if len(opts) == 1 else jnp.stack(steps)[optimizer_index]
    return jnp.clip(optax.apply_updates(u, step), -u_max, u_max), tuple(states), loss

  return init, update


def optimise_actions(model: DynamicsModel, params: Any, history: jax.Array,
                     past_actions: jax.Array, ee_pose: jax.Array, actions: jax.Array,
                     target: jax.Array, horizon: jax.Array, learning_rate: jax.Array,
                     n_steps: jax.Array, u_max: jax.Array, max_steps: int,
                     optimizer: str | tuple[str, ...] = "sgd", remat: bool = True,
                     optimizer_index: jax.Array | int = 0) -> tuple[jax.Array, jax.Array]:
  """Improves ``actions`` (T_max, 3) by ``n_steps`` (<= max_steps) projected gradient steps.

  Returns (actions, the shape error before the last update). ``optimizer`` names an
  optax optimizer in OPTIMIZERS (the paper uses SGD), or is a tuple of names of which
  the traced ``optimizer_index`` chooses one. ``remat``: see
  :meth:`DynamicsModel.rollout` (off trades memory for a faster solve of few tasks).
  A concrete horizon longer than the buffer is refused (:func:`check_horizon`).
  """
  init, update = _projected_solver(model, params, history, past_actions, ee_pose, target,
                                   horizon, learning_rate, u_max, optimizer, remat,
                                   optimizer_index)

  def body(i, carry):
    u, state, _ = carry
    new_u, new_state, loss = update(u, state)
    live = i < n_steps  # steps past n_steps leave everything as it is
    u = jnp.where(live, new_u, u)
    state = jax.tree_util.tree_map(lambda a, b: jnp.where(live, a, b), new_state, state)
    return u, state, jnp.where(live, loss, carry[2])

  actions = jnp.clip(actions, -u_max, u_max)
  carry = (actions, init(actions), jnp.asarray(jnp.inf, actions.dtype))
  actions, _, loss = jax.lax.fori_loop(0, max_steps, body, carry)
  return actions, loss


def plan_errors(model: DynamicsModel, params: Any, history: jax.Array, past_actions: jax.Array,
                ee_pose: jax.Array, actions: jax.Array, target: jax.Array, horizon: jax.Array,
                learning_rate: jax.Array, n_steps: int, u_max: jax.Array,
                optimizer: str = "sgd", remat: bool = True) -> jax.Array:
  """The shape error (m²) of the plan before each of ``n_steps`` steps of
  :func:`optimise_actions`'s solve and after the last: (n_steps + 1,). Shows how far
  more gradient steps, or another optimizer, would take one control step's plan."""
  init, update = _projected_solver(model, params, history, past_actions, ee_pose, target,
                                   horizon, learning_rate, u_max, optimizer, remat)

  def body(carry, _):
    u, state, loss = update(*carry)
    return (u, state), loss

  actions = jnp.clip(actions, -u_max, u_max)
  (actions, _), losses = jax.lax.scan(body, (actions, init(actions)), None, length=n_steps)
  final = shape_error(model, params, history, past_actions, ee_pose, actions, target, horizon,
                      remat)
  return jnp.concatenate([losses, final[None]])


def warm_start(actions: jax.Array) -> jax.Array:
  """The rest of the sequence for the next control step: shift by one, pad with zeros."""
  return jnp.concatenate([actions[1:], jnp.zeros_like(actions[:1])])
