"""Shrinking-horizon gradient MPC through a learned dynamics model (paper, Algorithm 1).

At each control step the action sequence over the remaining horizon is improved by
``n_steps`` gradient steps on the squared shape error at the end of the horizon,
``|X̂_T - X^d|²``, through ``model.rollout`` (``lax.scan``), each followed by a
projection onto |u| <= u_max per component. The action buffer has a fixed length
(the longest horizon) and the live horizon is a traced integer, so one compiled
program serves every step of a shrinking horizon and every horizon of a sweep.
Learning rate, step count, horizon and the choice among a static tuple of optimizers
are traced too: ``jax.vmap`` with ``in_axes`` maps the solver over hyperparameter grids
as well as tasks. The step count bounds a ``while`` loop, so fewer steps cost less; the
horizon does not shorten the rollout, whose reverse-mode derivative needs a scan of static
length over the whole buffer (actions past the horizon only get a zero gradient).

The solvers (:data:`OPTIMIZERS`; each ``"name:value"`` of ``control.solvers``):

* first-order, on ``jax.grad`` of the shape error: ``sgd``, ``momentum``, ``adam`` (their
  state restarts at every control step, as in the committed runs) and ``momentum_carried``,
  ``adam_carried`` (their state is carried from one control step to the next and shifted
  with the warm start, so Adam's moments build up); the value is the learning rate;
* ``levenberg_marquardt``: the shape error is a least squares, ``|r(u)|²`` with
  ``r = X̂_T - X^d`` (2K numbers) in 3T unknowns, so one step solves the damped
  Gauss-Newton system in the 2K-dimensional residual space,
  ``du = -Jᵀ (J Jᵀ + λ s I)⁻¹ r`` (J from 2K vector-Jacobian products through the rollout,
  in units of u_max; s = trace(J Jᵀ) / 2K), and keeps it only if the error falls; λ
  shrinks after a kept step, though never below its starting value, and grows after a
  refused one, and is carried across control steps; the value is the starting (and
  least) λ. Written here rather than taken from optimistix,
  whose least-squares solvers know no bounds on u and run their own stopping loop, where
  the MPC needs a projected step under a fixed, traced budget;
* ``mppi``: model-predictive path integral control over the same learned model,
  :data:`MPPI_SAMPLES` perturbed sequences (Gaussian, the value times u_max, inside the
  horizon) rolled out at once and averaged with weights ``exp(-(c - c_min) / (τ (c̄ -
  c_min)))``, τ = :data:`MPPI_TEMPERATURE`; the unperturbed plan is one of the samples. No
  gradient; its random key is carried.

A program may hold several solvers (a static tuple) and choose among them by a traced
index through ``lax.switch``. With one index for a whole call (unbatched under ``vmap``)
only the chosen solver runs, so one compiled program serves every solver of a study. With
an index per setting (batched) ``vmap`` turns the switch into a select and every solver
runs on every setting: first-order ones share one gradient, but Levenberg-Marquardt and
MPPI add their own cost.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dlom_jax.models.dynamics import DynamicsModel
from dlom_jax.utils import concrete

OPTIMIZERS = ("sgd", "adam", "momentum", "adam_carried", "momentum_carried",
              "levenberg_marquardt", "mppi")
# Each solver's revision: a change to what a solver does bumps its entry, so that a saved
# result of the old code is not taken for the new one (the solver study runs such a point
# again: solver_study.point_fingerprint). 2 for Levenberg-Marquardt: λ's floor (_LM_RANGE).
SOLVER_REVISIONS = {**{name: 1 for name in OPTIMIZERS}, "levenberg_marquardt": 2}
_OPTAX = {"sgd": optax.sgd, "adam": optax.adam, "momentum": lambda lr: optax.sgd(lr, 0.9)}
MPPI_SAMPLES = 64  # sequences per MPPI iteration, the unperturbed one included
MPPI_TEMPERATURE = 0.1  # of the samples' mean cost above the best one's
# λ as a factor of its starting value. It never falls below that value: carried across
# control steps, a λ free to shrink falls to nothing, and at a short horizon an undamped
# Gauss-Newton step can chase the learned model's error with the whole action bound.
_LM_RANGE = (1.0, 1e6)


def check_horizon(horizon: Any, buffer: int) -> None:
  """Refuses a concrete horizon longer than the action buffer (``buffer`` steps) or below 1.

  Under ``jit`` the horizon is traced and cannot be read; the programs that trace it size
  their buffers from the settings' longest horizon (``episodes_program``).
  """
  values = concrete(horizon)
  if values is not None and values.size and (values.max() > buffer or values.min() < 1):
    raise ValueError(f"horizon {values.tolist()}: the action buffer holds {buffer} steps; "
                     f"a horizon must lie in 1..{buffer} (it would otherwise be cut short "
                     "silently)")


def check_target_shape(history: Any, target: Any) -> None:
  """Refuses a target that is not (K, 2), the shape of the history's (H, K, 2) states: the
  shape error would broadcast it against the prediction instead (shapes are static under
  jit, so this costs nothing there)."""
  want = tuple(jnp.shape(history)[-2:])
  if jnp.shape(target) != want:
    raise ValueError(f"target of shape {jnp.shape(target)}: expected {want}, the measured "
                     f"shape's {want[0]} keypoints (x, y)")


def check_solve(history: Any, target: Any, learning_rate: Any, n_steps: Any,
                u_max: Any) -> None:
  """Refuses a solve's inputs that would run it silently wrong: a misshapen target and,
  where they are concrete, a negative or non-finite learning rate, a negative step count
  or a command bound that is not (3,) finite values >= 0."""
  check_target_shape(history, target)
  for name, value in (("learning_rate", learning_rate), ("n_steps", n_steps),
                      ("u_max", u_max)):
    v = concrete(value)
    if v is not None and not (np.isfinite(v).all() and (v >= 0).all()):
      shown = v.tolist() if v.dtype.kind in "iub" else np.round(v.astype(float), 6).tolist()
      raise ValueError(f"{name}={shown}: must be finite and >= 0")
  if jnp.shape(u_max) not in ((), (3,)):
    raise ValueError(f"u_max of shape {jnp.shape(u_max)}: expected (3,), the bound on "
                     "[dx, dy, dθ]")


def final_shape(model: DynamicsModel, params: Any, history: jax.Array, past_actions: jax.Array,
                ee_pose: jax.Array, actions: jax.Array, horizon: jax.Array,
                remat: bool = True) -> jax.Array:
  """X̂ after the first ``horizon`` of ``actions`` (T_max, 3): (K, 2)."""
  check_horizon(horizon, actions.shape[-2])
  traj = model.rollout(params, history, past_actions, ee_pose, actions, remat=remat)
  return jax.lax.dynamic_index_in_dim(traj, horizon - 1, keepdims=False)


def shape_error(model: DynamicsModel, params: Any, history: jax.Array, past_actions: jax.Array,
                ee_pose: jax.Array, actions: jax.Array, target: jax.Array,
                horizon: jax.Array, remat: bool = True) -> jax.Array:
  """|X̂_horizon - X^d|² after the first ``horizon`` of ``actions`` (T_max, 3).

  Actions after the horizon do not reach the state it reads, so their gradient is zero.
  """
  check_target_shape(history, target)
  final = final_shape(model, params, history, past_actions, ee_pose, actions, horizon, remat)
  return jnp.sum(jnp.square(final - target))


def solver_names(optimizer: str | tuple[str, ...]) -> tuple[str, ...]:
  """``optimizer`` as a tuple of solver names, each checked against :data:`OPTIMIZERS`."""
  names = (optimizer,) if isinstance(optimizer, str) else tuple(optimizer)
  for name in names:
    if name not in OPTIMIZERS:
      raise ValueError(f"optimizer {name!r}: choose one of {sorted(OPTIMIZERS)}")
  if not names:
    raise ValueError("optimizer: need at least one")
  return names


def _carried(name: str) -> bool:
  return name.endswith("_carried") or name in ("levenberg_marquardt", "mppi")


def _optax(name: str, learning_rate):
  return _OPTAX[name.removesuffix("_carried")](learning_rate)


def init_solver_state(optimizer: str | tuple[str, ...], actions: jax.Array) -> tuple:
  """The solvers' state for a fresh plan ``actions`` (T_max, 3): one entry per solver.

  A first-order solver's is its optax state; Levenberg-Marquardt's its damping λ (as a
  factor of the starting value); MPPI's its random key. The learning rate does not enter
  it, so it can be built before the (traced) settings are known."""
  out = []
  for name in solver_names(optimizer):
    if name == "levenberg_marquardt":
      out.append(jnp.ones((), actions.dtype))
    elif name == "mppi":
      out.append(jax.random.PRNGKey(0))
    else:
      out.append(_optax(name, 1.0).init(actions))
  return tuple(out)


def next_solver_state(optimizer: str | tuple[str, ...], state: tuple, actions: jax.Array,
                      fresh: jax.Array) -> tuple:
  """The state for the next control step: shifted by one step as :func:`warm_start`
  shifts the plan (every array shaped like the plan), or, where ``fresh`` (a new waypoint,
  a new plan of zeros), started again; MPPI's key runs on either way."""
  names = solver_names(optimizer)
  init = init_solver_state(names, actions)

  def shift(leaf):
    return warm_start(leaf) if leaf.shape == actions.shape else leaf

  return tuple(s if n == "mppi" else  # the key runs on: a new plan needs new samples
               jax.tree_util.tree_map(lambda a, b: jnp.where(fresh, a, shift(b)), i, s)
               for n, i, s in zip(names, init, state))


def _projected_solver(model: DynamicsModel, params: Any, history: jax.Array,
                      past_actions: jax.Array, ee_pose: jax.Array, target: jax.Array,
                      horizon: jax.Array, learning_rate: jax.Array, u_max: jax.Array,
                      optimizer: str | tuple[str, ...], remat: bool, optimizer_index=0):
  """(start, update): ``start(u, carried)`` is the solve's first state (the carried one for
  solvers that carry it, a fresh one for the others); ``update(u, state) -> (u', state',
  loss at u)`` is one step of the chosen solver, projected onto |u| <= u_max.

  With several solvers the traced ``optimizer_index`` picks whose step is taken (through
  ``lax.switch``; see the module's docstring); the first-order solvers share one gradient,
  and their states all advance on it.
  """
  names = solver_names(optimizer)
  first_order = [n for n in names if n.removesuffix("_carried") in _OPTAX]
  opts = {n: _optax(n, learning_rate) for n in first_order}

  def residual(u):
    return (final_shape(model, params, history, past_actions, ee_pose, u, horizon, remat)
            - target).reshape(-1)

  def loss_of(u):
    return jnp.sum(jnp.square(residual(u)))

  loss_and_grad = jax.value_and_grad(loss_of)

  def lm_step(u, rho):
    r, vjp = jax.vjp(residual, u)
    rows = jax.vmap(lambda e: vjp(e)[0])(jnp.eye(r.shape[0], dtype=r.dtype)) * u_max  # (m,T,3)
    # J Jᵀ is singular once 3 x horizon < 2K (a short horizon moves fewer numbers than
    # the shape has): solve in its eigenbasis and drop the null directions, which Jᵀ maps
    # to nothing but float32 noise over λ.
    gram = jnp.einsum("mtc,ntc->mn", rows, rows)
    eig, basis = jnp.linalg.eigh(gram)
    scale = jnp.sum(eig) / r.shape[0] + 1e-30
    lam = learning_rate * rho * scale
    coef = jnp.where(eig > 1e-6 * jnp.max(eig), (basis.T @ r) / (eig + lam), 0.0)
    dz = -jnp.einsum("mtc,m->tc", rows, basis @ coef)
    candidate = jnp.clip(u + dz * u_max, -u_max, u_max)
    loss, new_loss = jnp.sum(jnp.square(r)), loss_of(candidate)
    better = new_loss < loss
    rho = jnp.clip(jnp.where(better, rho / 3.0, rho * 4.0), *_LM_RANGE)
    return jnp.where(better, candidate, u), rho, loss

  def mppi_step(u, key):
    key, sub = jax.random.split(key)
    steps = jnp.arange(u.shape[0])[:, None] < horizon  # perturb only what the cost reads
    noise = jax.random.normal(sub, (MPPI_SAMPLES,) + u.shape, u.dtype)
    noise = (noise * learning_rate * u_max * steps).at[0].set(0.0)
    samples = jnp.clip(u + noise, -u_max, u_max)
    costs = jax.vmap(loss_of)(samples)
    spread = MPPI_TEMPERATURE * (jnp.mean(costs) - jnp.min(costs)) + 1e-30
    weights = jax.nn.softmax(-(costs - jnp.min(costs)) / spread)
    return jnp.einsum("s,stc->tc", weights, samples), key, costs[0]

  def start(u, carried):
    fresh = init_solver_state(names, u)
    return tuple(c if _carried(n) else f for n, c, f in zip(names, carried, fresh))

  # The solvers in groups that share their work: the first-order ones share one gradient
  # and are chosen among by a select; Levenberg-Marquardt and MPPI are groups of their
  # own. lax.switch picks the group: with an unbatched index (one solver for a whole
  # program call) only that group runs; with a batched one vmap turns it into a select
  # and every group runs.
  groups = ([tuple(first_order)] if first_order else []) + [
      (n,) for n in names if n in ("levenberg_marquardt", "mppi")]
  group_of = jnp.asarray([next(g for g, grp in enumerate(groups) if n in grp) for n in names],
                         jnp.int32)

  def group_update(members):
    def run(u, states):
      states = list(states)
      if members == ("levenberg_marquardt",) or members == ("mppi",):
        i = names.index(members[0])
        step = lm_step if members[0] == "levenberg_marquardt" else mppi_step
        new_u, states[i], loss = step(u, states[i])
        return new_u, tuple(states), loss
      loss, grad = loss_and_grad(u)
      moves = []
      for name in members:
        i = names.index(name)
        step, states[i] = opts[name].update(grad, states[i], u)
        moves.append(jnp.clip(optax.apply_updates(u, step), -u_max, u_max))
      if len(members) == 1:
        return moves[0], tuple(states), loss
      # The chosen first-order solver's move; every one's state advances on the shared
      # gradient (only the chosen one's is ever read by its setting).
      pick = jnp.asarray([members.index(n) if n in members else 0 for n in names],
                         jnp.int32)[optimizer_index]
      return jnp.stack(moves)[pick], tuple(states), loss
    return run

  branches = [group_update(g) for g in groups]

  def update(u, states):
    if len(branches) == 1:
      return branches[0](u, states)
    return jax.lax.switch(group_of[optimizer_index], branches, u, states)

  return start, update


def solve_actions(model: DynamicsModel, params: Any, history: jax.Array,
                  past_actions: jax.Array, ee_pose: jax.Array, actions: jax.Array,
                  target: jax.Array, horizon: jax.Array, learning_rate: jax.Array,
                  n_steps: jax.Array, u_max: jax.Array, max_steps: int,
                  optimizer: str | tuple[str, ...] = "sgd", remat: bool = True,
                  optimizer_index: jax.Array | int = 0,
                  state: tuple | None = None) -> tuple[jax.Array, tuple, jax.Array]:
  """Improves ``actions`` (T_max, 3) by ``n_steps`` (<= max_steps) steps of the solver.

  Returns (actions, the solvers' state after the solve, the shape error before the last
  step). ``optimizer`` names a solver of :data:`OPTIMIZERS` (the paper uses SGD), or is a
  tuple of names of which the traced ``optimizer_index`` chooses one. ``state`` is the
  state a previous control step left (:func:`next_solver_state`); solvers that carry none
  start afresh whatever it holds, and ``None`` starts them all afresh. ``remat``: see
  :meth:`DynamicsModel.rollout` (off trades memory for a faster solve of few tasks).
  A concrete horizon longer than the buffer is refused (:func:`check_horizon`).
  """
  check_solve(history, target, learning_rate, n_steps, u_max)
  start, update = _projected_solver(model, params, history, past_actions, ee_pose, target,
                                    horizon, learning_rate, u_max, optimizer, remat,
                                    optimizer_index)
  actions = jnp.clip(actions, -u_max, u_max)
  if state is None:
    state = init_solver_state(optimizer, actions)

  def body(_, carry):
    u, s, _ = carry
    return update(u, s)

  carry = (actions, start(actions, state), jnp.asarray(jnp.inf, actions.dtype))
  # A traced bound: the loop stops after n_steps, so a smaller budget costs less.
  return jax.lax.fori_loop(0, jnp.minimum(n_steps, max_steps), body, carry)


def optimise_actions(model: DynamicsModel, params: Any, history: jax.Array,
                     past_actions: jax.Array, ee_pose: jax.Array, actions: jax.Array,
                     target: jax.Array, horizon: jax.Array, learning_rate: jax.Array,
                     n_steps: jax.Array, u_max: jax.Array, max_steps: int,
                     optimizer: str | tuple[str, ...] = "sgd", remat: bool = True,
                     optimizer_index: jax.Array | int = 0) -> tuple[jax.Array, jax.Array]:
  """:func:`solve_actions` from a fresh solver state: (actions, the shape error before the
  last step)."""
  actions, _, loss = solve_actions(model, params, history, past_actions, ee_pose, actions,
                                   target, horizon, learning_rate, n_steps, u_max, max_steps,
                                   optimizer, remat, optimizer_index)
  return actions, loss


def plan_errors(model: DynamicsModel, params: Any, history: jax.Array, past_actions: jax.Array,
                ee_pose: jax.Array, actions: jax.Array, target: jax.Array, horizon: jax.Array,
                learning_rate: jax.Array, n_steps: int, u_max: jax.Array,
                optimizer: str = "sgd", remat: bool = True) -> jax.Array:
  """The shape error (m²) of the plan before each of ``n_steps`` steps of
  :func:`optimise_actions`'s solve and after the last: (n_steps + 1,). Shows how far
  more gradient steps, or another optimizer, would take one control step's plan."""
  return plan_solve(model, params, history, past_actions, ee_pose, actions, target, horizon,
                    learning_rate, n_steps, u_max, optimizer, remat)[0]


def plan_solve(model: DynamicsModel, params: Any, history: jax.Array, past_actions: jax.Array,
               ee_pose: jax.Array, actions: jax.Array, target: jax.Array, horizon: jax.Array,
               learning_rate: jax.Array, n_steps: int, u_max: jax.Array,
               optimizer: str = "sgd", remat: bool = True) -> tuple[jax.Array, jax.Array]:
  """:func:`plan_errors` (n_steps + 1,) and the plan after the last step (T_max, 3)."""
  check_solve(history, target, learning_rate, n_steps, u_max)
  _, update = _projected_solver(model, params, history, past_actions, ee_pose, target,
                                horizon, learning_rate, u_max, optimizer, remat)

  def body(carry, _):
    u, state, loss = update(*carry)
    return (u, state), loss

  actions = jnp.clip(actions, -u_max, u_max)
  state = init_solver_state(optimizer, actions)  # a fresh solve: nothing carried in
  (actions, _), losses = jax.lax.scan(body, (actions, state), None, length=n_steps)
  final = shape_error(model, params, history, past_actions, ee_pose, actions, target, horizon,
                      remat)
  return jnp.concatenate([losses, final[None]]), actions


def warm_start(actions: jax.Array) -> jax.Array:
  """The rest of the sequence for the next control step: shift by one, pad with zeros."""
  return jnp.concatenate([actions[1:], jnp.zeros_like(actions[:1])])
