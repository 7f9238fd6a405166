"""The closed loop: gradient MPC on the learned model, executed in a plant.

One episode is a ``lax.scan`` over control steps. Each step measures the plant,
optimises the remaining action sequence toward the current waypoint
(:func:`dlom_jax.control.mpc.solve_actions`), executes the first action, warm-starts
the rest (and the solver's state, for the solvers that carry it), and moves to the next
waypoint once the shape is within ``switch_tol`` of this one or after
``steps_per_waypoint`` steps, which is also the MPC's shrinking horizon; on the last
waypoint (the target) a new horizon starts when one runs out. Position-only MPC
is the same loop with a single waypoint.

The plant is the MJX simulator (:class:`SimPlant`, the benchmark) or the learned model
itself (:class:`ModelPlant`, :func:`model_loop`): with no model error left, whatever
stalls there stalls from the optimisation alone. Both run the one loop,
:func:`episode_segment`.

Hyperparameters are arrays, so ``jax.vmap(run, in_axes=...)`` maps an episode over
tasks and hyperparameter grids in one program.

Sensing noise, missing keypoints, actuation delay and a plant rod unlike the training rod
(:mod:`dlom_jax.control.perturbations`) enter through :func:`episode_init`'s ``perturb``;
without it the loop is the unperturbed one.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dlom_jax.control.mpc import (check_horizon, init_solver_state, next_solver_state,
                                  solve_actions, warm_start)
from dlom_jax.control.perturbations import (PerturbState, Perturbation, check_estimate,
                                            delay_command, episode_key, init_perturb_state,
                                            measure, rod_model)
from dlom_jax.models.dynamics import DynamicsModel
from dlom_jax.sim import DLOEnv, statics
from dlom_jax.sim.env import State
from dlom_jax.utils import concrete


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
  # () int32: which of the program's optimizers (its static ``optimizer`` tuple) this
  # setting uses; 0 when the program has one.
  optimizer: jax.Array | int = 0
  # () N: the closed loop's tension guard (:func:`tension_guard`; 0: off). Traced, so one
  # program runs guarded and unguarded settings side by side; a concrete 0 (the default)
  # leaves the guard out of the program.
  max_tension: jax.Array | float = 0.0
  # () m: on the target, the loop holds the gripper still while the measured shape error
  # is below this (0: off), so a shape already reached is kept rather than optimised
  # past; traced and left out of the program when a concrete 0, as the guard.
  hold_tol: jax.Array | float = 0.0
  # () int32: the position-only horizon that replaces a force-space path on which the
  # exact map finds an infeasible wrench (0: off); read when the waypoints are planned
  # (strategies.episodes_program), not by the loop.
  fallback_horizon: jax.Array | int = 0
  # Static: the optimizer tuple that ``optimizer`` indexes, as strategies.stack_settings
  # built it, so that a program running another tuple refuses the Hyper rather than read
  # an in-range index as another solver (strategies.run_episodes); () where not recorded.
  optimizers: tuple[str, ...] = struct.field(pytree_node=False, default=())


@struct.dataclass
class Observation:
  """What the controller measures after a control step."""

  keypoints: jax.Array  # (K, 2)
  ee_pose: jax.Array  # (3,)
  wrench: jax.Array  # (3,) the clamp's [Fx, Fy, Mz]
  applied_u: jax.Array  # (3,) the velocity the last command actually moved the gripper by


@dataclasses.dataclass(frozen=True)
class SimPlant:
  """The MJX simulator as the plant; its state is a :class:`dlom_jax.sim.env.State`.

  ``model``: the MJX model of its rod, when not ``env``'s (a test rod, :meth:`with_rod`);
  ``stiffness_scale``: that rod's bending stiffness over ``env``'s; ``learned_shape``:
  a learned F2PT's map wrench (3,) -> keypoints (K, 2), for the perturbations' ``f2pt``
  estimate of missing keypoints (:func:`dlom_jax.control.perturbations.measure`).
  """

  env: DLOEnv
  model: Any = None
  stiffness_scale: Any = None
  learned_shape: Callable[[jax.Array], jax.Array] | None = None

  @property
  def u_max(self) -> jax.Array:
    return jnp.asarray(self.env.cfg.u_max)

  def observe(self, state: State) -> Observation:
    return Observation(state.keypoints, state.ee_pose, state.wrench, state.applied_u)

  def step(self, state: State, u: jax.Array) -> tuple[State, Observation]:
    state = self.env.step(state, u, self.model)
    return state, self.observe(state)

  def with_rod(self, stiffness_scale: jax.Array, damping_scale: jax.Array) -> "SimPlant":
    """The same simulator with the test rod (scalars, possibly traced): see
    :func:`dlom_jax.control.perturbations.rod_model`."""
    return SimPlant(self.env, rod_model(self.env, stiffness_scale, damping_scale),
                    stiffness_scale, self.learned_shape)

  def static_shape(self, wrench: jax.Array) -> jax.Array:
    """The training rod's static shape at ``wrench`` (3,): keypoints (K, 2), the exact map
    (the controller's model of the rod, whatever the plant's rod is)."""
    return statics.keypoints_from_wrench(self.env.cfg, wrench)

  def start(self, state: State) -> State:
    """A start state of ``env``'s rod at rest, as this plant's rod senses it.

    At rest every hinge's bending moment k q_i balances the clamp's wrench, so the same
    shape held by a rod k times as stiff is held by k times the wrench (the shape at a
    given gripper pose does not depend on k). The stored start's wrench is scaled so; the
    first step recomputes everything from the positions.
    """
    if self.stiffness_scale is None:
      return state
    return state.replace(wrench=state.wrench * self.stiffness_scale)

  def unstable(self, state: State) -> jax.Array:
    return state.unstable


@dataclasses.dataclass(frozen=True)
class ModelPlant:
  """The learned dynamics model as the plant; its state is (history, past actions, pose).

  It senses no wrench (zeros), so the tension guard never acts on it.
  """

  model: DynamicsModel
  params: Any
  u_max_: tuple[float, float, float]

  @property
  def u_max(self) -> jax.Array:
    return jnp.asarray(self.u_max_)

  def observe(self, state: tuple) -> Observation:
    history, past, pose = state
    return Observation(history[-1], pose, jnp.zeros(3, history.dtype), past[-1])

  def step(self, state: tuple, u: jax.Array) -> tuple[tuple, Observation]:
    state, _ = self.model.advance(self.params, state, u)
    return state, self.observe(state)

  def with_rod(self, stiffness_scale: jax.Array, damping_scale: jax.Array) -> "ModelPlant":
    """The learned model has no rod to change: refuses scales other than 1 where they are
    concrete (traced ones cannot be read and are ignored)."""
    for name, value in (("stiffness_scale", stiffness_scale), ("damping_scale", damping_scale)):
      values = concrete(value)
      if values is not None and (values != 1).any():
        raise ValueError(f"{name}={values.tolist()}: the learned model as the plant has no rod "
                         "whose stiffness or damping could change; use the simulator (SimPlant)")
    return self

  static_shape = learned_shape = None  # it senses no wrench: no shape from force

  def start(self, state: tuple) -> tuple:
    return state

  def unstable(self, state: tuple) -> jax.Array:
    return ~jnp.isfinite(state[0]).all()


@struct.dataclass
class LoopCarry:
  """The closed loop's state between control steps (every field may be batched)."""

  plant: Any  # the plant's own state
  obs: Observation  # its last measurement
  history: jax.Array  # (H, K, 2) the measured keypoints, the current ones last
  past_actions: jax.Array  # (H - 1, 3) the applied velocities between them
  actions: jax.Array  # (T_max, 3) the warm-started plan
  waypoint: jax.Array  # () int32, the waypoint in use
  on_waypoint: jax.Array  # () int32, control steps spent on it
  solver: tuple  # the solvers' state (mpc.init_solver_state), one entry per optimizer
  # The perturbations' levels, key, held keypoints and pending commands; None: unperturbed.
  perturb: PerturbState | None = None
  # () int32: the ``on_waypoint`` a new horizon on the target starts from (None: 0). Below
  # 0 it lengthens that horizon: a path given up for position-only MPC
  # (strategies.fall_back) renews its long horizon as ``p_mpc`` does.
  restart: jax.Array | None = None


def shape_rmse(keypoints: jax.Array, target: jax.Array) -> jax.Array:
  """Root mean square keypoint distance (m) between two shapes (K, 2)."""
  if jnp.shape(keypoints) != jnp.shape(target):  # static: broadcasting would hide it
    raise ValueError(f"shapes {jnp.shape(keypoints)} and {jnp.shape(target)}: the RMSE "
                     "compares two shapes of the same keypoints")
  return jnp.sqrt(jnp.mean(jnp.sum(jnp.square(keypoints - target), axis=-1)))


def _off(value: jax.Array | float) -> bool:
  """Whether ``value`` is a concrete zero (a setting left at its default)."""
  return isinstance(value, (int, float)) and not value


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


def perturbed_start(plant: SimPlant | ModelPlant, start: Any, perturb: Perturbation | None,
                    task: jax.Array | int = 0) -> tuple[Any, Any, PerturbState | None, Any]:
  """(plant, start, sensing, the controller's first observation) of an episode perturbed
  by ``perturb`` (one row of levels; None: unperturbed, everything as given): the plant's
  test rod, the start as that rod senses it (:meth:`SimPlant.start`), the perturbations'
  state and a full first view through them, whose draws' key is :func:`episode_key` of the
  levels' seed and ``task``."""
  if perturb is None:
    return plant, start, None, plant.observe(start)
  check_estimate(perturb, plant.static_shape is not None, plant.learned_shape is not None)
  plant = plant.with_rod(perturb.stiffness_scale, perturb.damping_scale)
  start = plant.start(start)
  sensing, obs = init_perturb_state(perturb, episode_key(perturb.seed, task),
                                    plant.observe(start))
  return plant, start, sensing, obs


def perturbed_step(plant: SimPlant | ModelPlant, state: Any, u: jax.Array,
                   sensing: PerturbState | None) -> tuple[Any, Any, Any, PerturbState | None]:
  """One control step of ``plant`` under the command ``u`` (3,) through the perturbations
  of ``sensing`` (None: none): (state, the true observation, the controller's measurement
  of it, sensing). The command is executed ``delay`` steps late; the measurement has the
  noise, the missing keypoints and their estimate."""
  if sensing is None:
    state, obs = plant.step(state, u)
    return state, obs, obs, None
  executed, pending = delay_command(sensing.pending, u, sensing.levels.delay)
  state, obs = plant.step(state, executed)
  key, sub = jax.random.split(sensing.key)
  measured, seen = measure(sensing.levels, sub, obs, sensing.seen, plant.static_shape,
                           plant.learned_shape)
  return state, obs, measured, sensing.replace(key=key, seen=seen, pending=pending)


def episode_init(plant: SimPlant | ModelPlant, start: Any, history_length: int,
                 max_horizon: int, *, history: jax.Array | None = None,
                 past_actions: jax.Array | None = None,
                 actions: jax.Array | None = None,
                 optimizer: str | tuple[str, ...] = "sgd",
                 perturb: Perturbation | None = None,
                 task: jax.Array | int = 0) -> LoopCarry:
  """The loop's carry at ``start`` (the plant's state). By default the rod has been at
  rest (the history repeats the current shape, no past actions) and the plan is zero.
  ``optimizer``: the solver(s) :func:`episode_segment` will run, whose state it starts.

  ``perturb`` (one row of levels, :mod:`dlom_jax.control.perturbations`) perturbs the
  episode: the plant's rod becomes the test rod (a ``start`` at rest senses its wrench,
  :meth:`SimPlant.start`), the carry's observation and history are the controller's first
  measurement (a full view), and the draws' key is :func:`episode_key` of the levels' seed
  and ``task`` (the task's index in its batch).
  """
  _, start, sensing, obs = perturbed_start(plant, start, perturb, task)
  if history is None:
    history = jnp.repeat(obs.keypoints[None], history_length, axis=0)
  if past_actions is None:
    past_actions = jnp.zeros((history_length - 1, 3), obs.keypoints.dtype)
  if actions is None:
    actions = jnp.zeros((max_horizon, 3), obs.keypoints.dtype)
  if actions.shape[-2] != max_horizon:
    raise ValueError(f"actions of shape {actions.shape}: the plan buffer holds max_horizon="
                     f"{max_horizon} steps")
  zero = jnp.zeros((), jnp.int32)
  return LoopCarry(start, obs, history, past_actions, actions, zero, zero,
                   init_solver_state(optimizer, actions), sensing)


def episode_segment(plant: SimPlant | ModelPlant, model: DynamicsModel, params: Any,
                    carry: LoopCarry, waypoints: jax.Array, hyper: Hyper, *, n_steps: int,
                    max_grad_steps: int, optimizer: str | tuple[str, ...] = "sgd",
                    remat: bool = True) -> tuple[LoopCarry, dict]:
  """``n_steps`` more control steps from ``carry``; returns (carry, per-step arrays).

  ``waypoints`` (W, K, 2): waypoint ``hyper.n_waypoints - 1`` is the target (and so are
  any after it). The per-step arrays: ``rmse`` (T,) to the target, ``keypoints``
  (T, K, 2), ``actions`` (T, 3) as applied, ``waypoint`` (T,) in use during the step and
  ``predicted`` (T,) the model's final shape error (m²) for the optimised plan.
  Splitting an episode into segments changes nothing in it; it lets a long run report
  progress and save its carry between segments. ``hyper.max_tension`` > 0 turns on
  :func:`tension_guard`; ``hyper.hold_tol`` > 0 commands zero on the target (the last
  waypoint) while the measured shape error is below it, whatever the guard left;
  ``optimizer``: see :func:`dlom_jax.control.mpc.solve_actions` (the carry's solver state
  must be :func:`episode_init`'s for the same ``optimizer``).

  A carry perturbed by :func:`episode_init` runs the plant's test rod, delays the commands
  and measures through the perturbations: the controller (the MPC, the switching test, the
  tension guard and the hold) reads the measurement, while ``rmse``, ``keypoints`` and
  ``actions`` stay the plant's true values, as does ``wrench`` (T, 3), which every
  episode keeps. Its per-step arrays add ``measured_keypoints`` (T, K, 2),
  ``measured_wrench`` (T, 3) and ``commands`` (T, 3),
  the commands as the controller sent them (after the tension guard and the hold);
  ``actions`` are those the plant executed, ``delay`` steps later.
  """
  max_horizon = carry.actions.shape[-2]
  check_horizon(hyper.steps_per_waypoint, max_horizon)
  want = jax.tree_util.tree_structure(init_solver_state(optimizer, carry.actions))
  if jax.tree_util.tree_structure(carry.solver) != want:
    raise ValueError(f"the carry's solver state was started for other solvers than "
                     f"{optimizer!r}: pass the same optimizer= to episode_init")
  u_max = plant.u_max
  last = hyper.n_waypoints - 1
  target = waypoints[last]
  if carry.perturb is not None:
    levels = carry.perturb.levels
    plant = plant.with_rod(levels.stiffness_scale, levels.damping_scale)

  def step(c: LoopCarry, _):
    goal = waypoints[c.waypoint]
    horizon = jnp.clip(hyper.steps_per_waypoint - c.on_waypoint, 1, max_horizon)
    actions, solver, predicted = solve_actions(
        model, params, c.history, c.past_actions, c.obs.ee_pose, c.actions, goal, horizon,
        hyper.learning_rate, hyper.grad_steps, u_max, max_grad_steps, optimizer, remat=remat,
        optimizer_index=hyper.optimizer, state=c.solver)
    u = actions[0]
    if not _off(hyper.max_tension):
      u = jnp.where(hyper.max_tension > 0,
                    tension_guard(u, c.obs.ee_pose, c.obs.wrench, hyper.max_tension), u)
    if not _off(hyper.hold_tol):
      # The cost has no term for staying put: a plan that reached the target keeps
      # moving the gripper and the rod drifts out of the band again.
      hold = (c.waypoint >= last) & (shape_rmse(c.obs.keypoints, target) < hyper.hold_tol)
      u = jnp.where(hold, jnp.zeros_like(u), u)
    state, obs, measured, p = perturbed_step(plant, c.plant, u, c.perturb)
    history = jnp.concatenate([c.history[1:], measured.keypoints[None]])
    past = jnp.concatenate([c.past_actions[1:], measured.applied_u[None]])
    timed_out = c.on_waypoint + 1 >= hyper.steps_per_waypoint
    switch = ((shape_rmse(measured.keypoints, goal) < hyper.switch_tol) | timed_out) & (
        c.waypoint < last)
    renew = timed_out & (c.waypoint >= last)  # the target's horizon ran out: start another
    restart = 0 if c.restart is None else c.restart
    # A new waypoint starts from a fresh sequence; otherwise warm-start the rest.
    solver = next_solver_state(optimizer, solver, actions, switch)
    actions = jnp.where(switch, jnp.zeros_like(actions), warm_start(actions))
    nxt = LoopCarry(state, measured, history, past, actions,
                    jnp.where(switch, c.waypoint + 1, c.waypoint),
                    jnp.where(switch, 0, jnp.where(renew, restart, c.on_waypoint + 1)),
                    solver, p, c.restart)
    out = {"rmse": shape_rmse(obs.keypoints, target), "keypoints": obs.keypoints,
           "actions": obs.applied_u, "waypoint": c.waypoint, "predicted": predicted,
           "wrench": obs.wrench}  # the plant's true wrench (a ModelPlant's: zeros)
    if p is not None:
      out.update(measured_keypoints=measured.keypoints, measured_wrench=measured.wrench,
                 commands=u)
    return nxt, out

  return jax.lax.scan(step, carry, None, length=n_steps)


def run_episode(env: DLOEnv, model: DynamicsModel, params: Any, start: State,
                waypoints: jax.Array, hyper: Hyper, *, n_steps: int, max_horizon: int,
                max_grad_steps: int, optimizer: str | tuple[str, ...] = "sgd",
                perturb: Perturbation | None = None) -> dict:
  """``n_steps`` control steps in the simulator from ``start`` through ``waypoints``
  (W, K, 2); the per-step arrays of :func:`episode_segment` and ``unstable``, the
  simulator's flag at the end. The model plans with the simulator's command limits.
  ``perturb``: one row of perturbation levels (see :func:`episode_init`)."""
  plant = SimPlant(env)
  model = model.for_plant(env.workspace)
  carry = episode_init(plant, start, model.history, max_horizon, optimizer=optimizer,
                       perturb=perturb)
  carry, out = episode_segment(plant, model, params, carry, waypoints, hyper, n_steps=n_steps,
                               max_grad_steps=max_grad_steps, optimizer=optimizer)
  out["unstable"] = plant.unstable(carry.plant)
  return out


def model_loop(model: DynamicsModel, params: Any, history: jax.Array, past_actions: jax.Array,
               ee_pose: jax.Array, actions: jax.Array, target: jax.Array, horizon: int,
               learning_rate: jax.Array, n_steps: int, u_max: jax.Array, n_control: int,
               optimizer: str = "sgd", remat: bool = True) -> jax.Array:
  """The MPC's loop with the learned model as the plant: the shape error (m²) after each
  of ``n_control`` control steps, (n_control,).

  The closed loop of :func:`episode_segment` with one waypoint, the target, and
  ``n_steps`` gradient steps per control step, the horizon shrinking from ``horizon`` to 1
  and starting again; ``actions`` (T, 3), T >= horizon, is the plan to warm-start from.
  The first control step has the full ``horizon``, wherever the given state was in its
  own. With no model error left, whatever stalls here is the optimisation's. ``u_max``
  (3,) must be concrete: it sets the model plant's static limits.
  """
  limits = concrete(u_max, np.float64)
  if limits is None:
    raise ValueError("u_max is traced: model_loop needs it concrete (the model plant's "
                     "limits are static); make it outside the jitted function")
  plant = ModelPlant(model, params, tuple(float(v) for v in limits))
  start = (history, past_actions, ee_pose)
  carry = episode_init(plant, start, model.history, actions.shape[-2], history=history,
                       past_actions=past_actions, actions=jnp.clip(actions, -u_max, u_max),
                       optimizer=optimizer)
  hyper = Hyper(learning_rate=jnp.asarray(learning_rate), grad_steps=jnp.asarray(n_steps),
                steps_per_waypoint=jnp.asarray(horizon), switch_tol=jnp.asarray(0.0),
                n_waypoints=jnp.asarray(1))
  _, out = episode_segment(plant, model, params, carry, target[None], hyper, n_steps=n_control,
                           max_grad_steps=n_steps, optimizer=optimizer, remat=remat)
  return jnp.square(out["rmse"]) * target.shape[-2]
