"""Shape-control strategies by name, and the one program that runs them over task batches.

* ``hybrid``: the paper's hybrid force-position strategy. P2FT maps the target to a
  wrench, waypoints are interpolated in force space from the sensed wrench and F2PT
  maps them back to shapes (:func:`dlom_jax.control.planner.plan_waypoints`); the
  gradient MPC tracks them in turn, ``steps_per_waypoint`` steps each at most. Its
  P2FT and F2PT are the committed ones, trained on moving rods.
* ``hybrid_anchored`` (ours): ``hybrid`` with the planner's end-point correction of
  F2PT's error (``anchor``; see :mod:`dlom_jax.control.planner`).
* ``hybrid_static`` (ours): ``hybrid`` whose P2FT and F2PT were trained on static
  equilibria, with the planner's feasibility repair (infeasible waypoints dropped).
* ``hybrid_exact`` (ours): ``hybrid`` planning with the exact static map
  (:mod:`dlom_jax.sim.statics`) and the repair: an oracle that isolates the idea of
  force-space planning from the learned maps' error. ``hybrid_exact_linear`` is the same
  without the repair, the paper's plain linear interpolation.
* ``hybrid_static_fallback`` (ours): ``hybrid_static`` that gives up a force-space path on
  which the exact map finds an infeasible wrench and runs ``p_mpc`` instead, over
  ``p_mpc_horizon`` (:func:`dlom_jax.control.planner.path_infeasible`, :func:`fall_back`).
* ``p_mpc``: position-only MPC. The target is the only waypoint and the horizon is
  ``p_mpc_horizon`` (200 steps) from the start, shrinking. ``p_mpc_short``: the same over
  Hybrid's ``steps_per_waypoint``, started again when it runs out.

All are the same closed loop (:func:`dlom_jax.control.closed_loop.episode_segment`) under
different :class:`Setting` rows, so :func:`episodes_program` runs any mix of strategies,
optimizers and hyperparameter settings over a batch of tasks as one jitted program,
vmapped over settings and over tasks through ``in_axes``; each setting may run under its
own perturbation levels (:mod:`dlom_jax.control.perturbations`). A learned policy (the PPO
baseline) plugs in through :func:`run_policy_episode`, which returns the per-step arrays
of the MPC's episodes that do not come from a plan.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax.config import STRATEGY_NAMES, ControlConfig
from dlom_jax.config.schema import OPTIMIZER_NAMES
from dlom_jax.control.closed_loop import (Hyper, LoopCarry, SimPlant, episode_init,
                                          episode_segment, perturbed_start, perturbed_step,
                                          shape_rmse)
from dlom_jax.control.mpc import solver_names
from dlom_jax.control.perturbations import Perturbation, check_computed, stack_perturbations
from dlom_jax.control.planner import (PLANNERS, path_infeasible, plan_waypoints,
                                      waypoint_feasibility)
from dlom_jax.models.dynamics import DynamicsModel
from dlom_jax.models.representation import RepresentationModel
from dlom_jax.sim import DLOEnv, SimulationError, derived_data_mask
from dlom_jax.sim.env import State
from dlom_jax.sim.statics import ExactRepresentation
from dlom_jax.utils import atomic_file


@dataclasses.dataclass(frozen=True)
class Setting:
  """One row of MPC hyperparameters (host-side); see :class:`Hyper`.

  ``planner`` names the representation maps the force-space planner uses (one of
  :data:`dlom_jax.control.planner.PLANNERS`); ``repair`` drops the waypoints that the
  planner's check finds infeasible.
  """

  label: str
  learning_rate: float
  grad_steps: int
  n_waypoints: int
  steps_per_waypoint: int
  switch_tol: float
  optimizer: str
  anchor: float = 0.0  # the planner's end-point correction (0: the paper's planner)
  planner: str = "moving"
  repair: bool = False
  max_tension: float = 0.0  # the closed loop's tension guard (N; 0: off)
  hold_tol: float = 0.0  # m: hold still on the target below this shape error (0: off)
  # Control steps of the position-only horizon that replaces a force-space path holding a
  # wrench the exact map finds infeasible (0: off; planner.path_infeasible).
  fallback_horizon: int = 0

  def __post_init__(self):
    for name in ("grad_steps", "n_waypoints", "steps_per_waypoint"):
      if getattr(self, name) < 1:
        raise ValueError(f"setting {self.label!r}: {name}={getattr(self, name)} must be >= 1")
    if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
      raise ValueError(f"setting {self.label!r}: learning_rate={self.learning_rate} must be "
                       "finite and > 0")
    if not self.max_tension >= 0:
      raise ValueError(f"setting {self.label!r}: max_tension={self.max_tension} must be >= 0 "
                       "(0: the tension guard off)")
    if not self.hold_tol >= 0:
      raise ValueError(f"setting {self.label!r}: hold_tol={self.hold_tol} must be >= 0 "
                       "(0: no hold)")
    if self.optimizer not in OPTIMIZER_NAMES:
      raise ValueError(f"setting {self.label!r}: optimizer {self.optimizer!r}, choose one of "
                       f"{OPTIMIZER_NAMES}")
    if self.planner not in PLANNERS:
      raise ValueError(f"setting {self.label!r}: planner {self.planner!r}, choose one of "
                       f"{PLANNERS}")
    if self.fallback_horizon < 0:
      raise ValueError(f"setting {self.label!r}: fallback_horizon={self.fallback_horizon} must "
                       "be >= 0 (0: no fallback)")

  @property
  def plan_buffer(self) -> int:
    """The longest MPC horizon the setting plans over: the length of its plan buffer."""
    return max(self.steps_per_waypoint, self.fallback_horizon)


# The closed loop's options that are off at 0 (Setting and Hyper fields of that name):
# field -> (a setting that has it on is ..., what the loop then has).
OPTIONAL_FIELDS = {"max_tension": ("guarded", "tension guard"),
                   "hold_tol": ("holding", "hold on the target")}
# Setting fields that are off at 0 and that fingerprints and merge keys leave out when off,
# so that resume files and results from before them still match their twins.
OFF_AT_ZERO = tuple(OPTIONAL_FIELDS) + ("fallback_horizon",)


# name -> (planner, repair, anchor); the position-only strategies, not here, have a single
# waypoint.
_HYBRIDS = {"hybrid": ("moving", False, 0.0), "hybrid_anchored": ("moving", False, 1.0),
            "hybrid_static": ("static", True, 0.0), "hybrid_exact": ("exact", True, 0.0),
            "hybrid_exact_linear": ("exact", False, 0.0),
            "hybrid_static_fallback": ("static", True, 0.0)}
# The hybrids that give up a path the exact map finds infeasible for position-only MPC
# over control.p_mpc_horizon (planner.path_infeasible).
_FALLBACKS = ("hybrid_static_fallback",)


def parse_solver(text: str) -> tuple[str, float]:
  """``"adam:0.01"`` -> ("adam", 0.01)."""
  name, _, lr = text.partition(":")
  try:
    return name, float(lr)
  except ValueError:
    raise ValueError(f"solver {text!r}: write optimizer:learning_rate, e.g. adam:0.01") from None


def strategy_setting(name: str, cc: ControlConfig, solver: str | None = None) -> Setting:
  """The named strategy's setting under ``cc`` (one of config.STRATEGY_NAMES).

  ``solver`` (``"optimizer:learning_rate"``) replaces ``cc.optimizer`` and
  ``cc.learning_rate``. ``p_mpc_short`` is position-only MPC over Hybrid's horizon
  ``steps_per_waypoint``, which starts again when it runs out, where ``p_mpc`` plans
  over ``p_mpc_horizon``.
  """
  opt, lr = parse_solver(solver) if solver else (cc.optimizer, cc.learning_rate)
  if name in _HYBRIDS:
    planner, repair, anchor = _HYBRIDS[name]
    return Setting(name, lr, cc.grad_steps, cc.n_waypoints, cc.steps_per_waypoint,
                   cc.switch_tol, opt, anchor=anchor, planner=planner, repair=repair,
                   max_tension=cc.max_tension, hold_tol=cc.hold_tol,
                   fallback_horizon=cc.p_mpc_horizon if name in _FALLBACKS else 0)
  if name == "p_mpc":
    return Setting(name, lr, cc.grad_steps, 1, cc.p_mpc_horizon, 0.0, opt,
                   max_tension=cc.max_tension, hold_tol=cc.hold_tol)
  if name == "p_mpc_short":
    return Setting(name, lr, cc.grad_steps, 1, cc.steps_per_waypoint, 0.0, opt,
                   max_tension=cc.max_tension, hold_tol=cc.hold_tol)
  raise ValueError(f"strategy {name!r}: choose one of {STRATEGY_NAMES}; "
                   "learned policies run through run_policy_episode")


def strategy_settings(cc: ControlConfig) -> list[Setting]:
  """``cc.strategies`` under each of ``cc.solvers`` (or ``cc.optimizer`` alone), then all
  of them again under each guard of ``cc.max_tension_sweep``.

  With several solvers the first keeps the strategy's name and the others are labelled
  ``<strategy>@<solver>``, e.g. ``hybrid@adam:0.01``; a swept guard appends
  ``@max_tension=<N>``, e.g. ``hybrid@max_tension=1``.
  """
  solvers = cc.solvers or (None,)
  base = [dataclasses.replace(strategy_setting(name, cc, solver),
                              label=name if i == 0 else f"{name}@{solver}")
          for i, solver in enumerate(solvers) for name in cc.strategies]
  return with_guards(base, cc.max_tension_sweep)


def with_guards(settings: list[Setting], guards: tuple[float, ...],
                separator: str = "@") -> list[Setting]:
  """``settings``, then all of them again under each tension guard of ``guards`` (N),
  labelled ``<label><separator>max_tension=<N>`` (``control.max_tension_sweep``)."""
  return settings + [dataclasses.replace(s, label=f"{s.label}{separator}max_tension={t:g}",
                                         max_tension=t)
                     for t in guards for s in settings]


def optimizer_names(settings: list[Setting]) -> tuple[str, ...]:
  """The optimizers of ``settings`` in order of first use: a program's static tuple."""
  return tuple(dict.fromkeys(s.optimizer for s in settings))


def stack_settings(settings: list[Setting], optimizers: tuple[str, ...] | None = None,
                   shared_solver: bool = False) -> Hyper:
  """The settings as one Hyper with a leading axis (S,).

  ``optimizers``: the program's static tuple that ``optimizer`` indexes (default: the
  settings' own, :func:`optimizer_names`). ``shared_solver``: the settings share one
  optimizer and step budget, and ``optimizer`` and ``grad_steps`` become scalars: a
  program called so runs only that solver, and only that many steps, for every setting
  (see :class:`EpisodesProgram`).
  """
  names = optimizer_names(settings) if optimizers is None else tuple(optimizers)
  for s in settings:
    if s.optimizer not in names:
      raise ValueError(f"setting {s.label!r}: optimizer {s.optimizer!r} is not one of the "
                       f"program's {names}")
  index = [names.index(s.optimizer) for s in settings]
  steps = [s.grad_steps for s in settings]
  if shared_solver:
    if len(set(index)) != 1 or len(set(steps)) != 1:
      raise ValueError("shared_solver: the settings must share one optimizer and grad_steps, "
                       f"not {sorted({s.optimizer for s in settings})} and {sorted(set(steps))}")
    index, steps = index[:1], steps[:1]
  shape = (lambda v: v[0]) if shared_solver else (lambda v: v)
  return Hyper(
      learning_rate=jnp.asarray([s.learning_rate for s in settings], jnp.float32),
      grad_steps=jnp.asarray(shape(steps), jnp.int32),
      steps_per_waypoint=jnp.asarray([s.steps_per_waypoint for s in settings], jnp.int32),
      switch_tol=jnp.asarray([s.switch_tol for s in settings], jnp.float32),
      n_waypoints=jnp.asarray([s.n_waypoints for s in settings], jnp.int32),
      anchor=jnp.asarray([s.anchor for s in settings], jnp.float32),
      optimizer=jnp.asarray(shape(index), jnp.int32),
      max_tension=jnp.asarray([s.max_tension for s in settings], jnp.float32),
      hold_tol=jnp.asarray([s.hold_tol for s in settings], jnp.float32),
      fallback_horizon=jnp.asarray([s.fallback_horizon for s in settings], jnp.int32),
      optimizers=names)


def fall_back(carry: LoopCarry, gave_up: jax.Array, hyper: Hyper) -> LoopCarry:
  """``carry`` (S, B) with the episodes ``gave_up`` (S, B) on their target from the start,
  under horizons of ``hyper.fallback_horizon`` (S,) control steps: position-only MPC, as
  ``p_mpc`` over that horizon. The loop's horizon is ``steps_per_waypoint`` less the steps
  spent on the waypoint, so the count starts, and restarts, that much below 0."""
  column = lambda x: jnp.broadcast_to(jnp.asarray(x), gave_up.shape[:1])[:, None]
  last = column(hyper.n_waypoints) - 1
  head = jnp.where(gave_up, column(hyper.steps_per_waypoint) - column(hyper.fallback_horizon),
                   0).astype(jnp.int32)
  return carry.replace(waypoint=jnp.where(gave_up, last, carry.waypoint).astype(jnp.int32),
                       on_waypoint=jnp.where(gave_up, head, carry.on_waypoint).astype(jnp.int32),
                       restart=head)


def hyper_row(hyper: Hyper, i: int) -> Hyper:
  """Setting ``i`` of a stacked Hyper (its shared scalar fields as they are)."""
  return jax.tree_util.tree_map(lambda x: x[i] if jnp.ndim(x) else x, hyper)


def _hyper_axes(hyper: Hyper) -> Hyper:
  """vmap's in_axes over settings: 0 for per-setting fields, None for shared scalars."""
  return jax.tree_util.tree_map(lambda x: 0 if jnp.ndim(x) else None, hyper)


@dataclasses.dataclass(frozen=True)
class RepresentationPair:
  """A P2FT and an F2PT with their parameters: what the force-space planner maps with."""

  p2ft: Any  # RepresentationModel or ExactRepresentation
  p2ft_params: Any
  f2pt: Any
  f2pt_params: Any


@dataclasses.dataclass(frozen=True)
class Models:
  """The learned models a strategy needs, with their parameters.

  ``p2ft``/``f2pt`` are the paper's planner models (trained on moving rods, the
  ``moving`` planner); ``static`` holds the equilibrium-trained pair, if loaded.
  """

  dynamics: DynamicsModel
  dynamics_params: Any
  p2ft: RepresentationModel
  p2ft_params: Any
  f2pt: RepresentationModel
  f2pt_params: Any
  static: RepresentationPair | None = None

  def planner(self, name: str, env: DLOEnv) -> RepresentationPair:
    """The maps of the planner ``name`` (``moving``, ``static`` or ``exact``)."""
    if name == "moving":
      return RepresentationPair(self.p2ft, self.p2ft_params, self.f2pt, self.f2pt_params)
    if name == "static":
      if self.static is None:
        raise ValueError("the static planner needs the equilibrium-trained P2FT and F2PT: "
                         "load them (--static-transformers DIR)")
      return self.static
    if name == "exact":
      return RepresentationPair(ExactRepresentation("exact_p2ft", env.cfg), None,
                                ExactRepresentation("exact_f2pt", env.cfg), None)
    raise ValueError(f"planner {name!r}: choose one of {PLANNERS}")

  def learned_shape(self, wrench: jax.Array) -> jax.Array:
    """The moving-rod F2PT's shape at ``wrench`` (3,): keypoints (K, 2), the closed loop's
    ``f2pt`` estimate of missing keypoints (:class:`dlom_jax.control.closed_loop.SimPlant`)."""
    return jnp.reshape(self.f2pt.predict(self.f2pt_params, wrench), (-1, 2))


@dataclasses.dataclass(frozen=True)
class EpisodesProgram:
  """Jitted closed-loop programs over S settings x B tasks, run in segments.

  ``init(starts, targets, hyper, perturb=None, history=None, past_actions=None) -> (carry,
  waypoints)`` plans each setting's waypoints with its own planner; ``history`` (B, H, K,
  2), the measured keypoints of the last H control steps, and ``past_actions`` (B, H - 1,
  3), the last H - 1 applied commands, start a rod in motion (by default each start has
  been at rest). ``segment(carry, waypoints, hyper) -> (carry, out)`` advances every
  episode by ``segment_steps`` control steps. ``starts`` is a State
  with a leading (B,) axis, ``targets`` (B, K, 2), ``hyper`` from :func:`stack_settings`;
  every output gains leading axes (S, B). One compiled segment serves the whole episode.
  ``optimizers`` and ``max_grad_steps`` are the program's static solver tuple and step
  bound; a ``hyper`` whose ``optimizer`` and ``grad_steps`` are scalars
  (``stack_settings(..., shared_solver=True)``) runs only that solver and that many steps
  on every setting, so one compiled program serves a whole grid of solvers and budgets;
  per-setting ones run every solver of the tuple (a select) and the most steps among them.
  ``perturb`` (from :func:`dlom_jax.control.perturbations.stack_perturbations`, one row per
  setting) perturbs the episodes: the levels travel in the carry, and each setting plans
  from its own measurement of the start (see :func:`dlom_jax.control.closed_loop.episode_init`).
  """

  init: Callable
  segment: Callable
  segment_steps: int
  n_steps: int
  max_horizon: int
  settings: tuple[Setting, ...] = ()
  optimizers: tuple[str, ...] = ()
  max_grad_steps: int = 0
  max_waypoints: int = 0

  def hyper(self, settings: list[Setting], shared_solver: bool = False) -> Hyper:
    """``settings`` (one per program setting, in its order) as this program's Hyper,
    refusing what its static sizes cannot hold."""
    if len(settings) != len(self.settings):
      raise ValueError(f"{len(settings)} settings for a program of {len(self.settings)}")
    for s, mine in zip(settings, self.settings):
      if (s.planner, s.repair) != (mine.planner, mine.repair):
        raise ValueError(f"setting {s.label!r}: planner {s.planner!r} (repair={s.repair}) where "
                         f"the program plans with {mine.planner!r} (repair={mine.repair})")
      if (s.fallback_horizon > 0) != (mine.fallback_horizon > 0):
        raise ValueError(f"setting {s.label!r}: fallback_horizon={s.fallback_horizon} where the "
                         f"program's setting {mine.label!r} has {mine.fallback_horizon}: a "
                         "fallback is on or off when the program is built")
      for name, have, most in (("grad_steps", s.grad_steps, self.max_grad_steps),
                               ("steps_per_waypoint", s.steps_per_waypoint, self.max_horizon),
                               ("fallback_horizon", s.fallback_horizon, self.max_horizon),
                               ("n_waypoints", s.n_waypoints, self.max_waypoints)):
        if have > most:
          raise ValueError(f"setting {s.label!r}: {name}={have} exceeds the program's {most}")
    return stack_settings(settings, self.optimizers, shared_solver)


def episodes_program(env: DLOEnv, models: Models, settings: list[Setting], *, n_steps: int,
                     segment_steps: int | None = None, remat: bool = True,
                     unroll: int = 1, optimizers: tuple[str, ...] | None = None,
                     max_grad_steps: int | None = None,
                     projection_gradient: str = "exact") -> EpisodesProgram:
  """Builds the programs; the static sizes (longest horizon, most gradient steps and
  waypoints, the optimizers) come from ``settings``, or from ``optimizers`` and
  ``max_grad_steps`` where given (a program that later calls will run with other solvers
  and budgets, :meth:`EpisodesProgram.hyper`). ``segment_steps`` must divide
  ``n_steps``; ``remat`` and ``unroll``: the MPC rollout's form (``control.remat``,
  ``control.unroll``); ``projection_gradient``: its derivative through the workspace
  projection (``control.projection_gradient``). The tension guard is each setting's own
  (``Setting.max_tension``); a program none of whose settings is guarded leaves the guard
  out, and refuses a later call that asks for it; the same holds for the hold on the
  target (``Setting.hold_tol``)."""
  seg = n_steps if segment_steps is None else segment_steps
  if seg < 1 or n_steps % seg:
    raise ValueError(f"segment_steps={segment_steps} must divide n_steps={n_steps}")
  settings = tuple(settings)
  max_horizon = max(s.plan_buffer for s in settings)
  max_steps = max([s.grad_steps for s in settings] + [max_grad_steps or 0])
  max_way = max(s.n_waypoints for s in settings)
  optimizers = tuple(dict.fromkeys(optimizer_names(list(settings)) + tuple(optimizers or ())))
  solver_names(optimizers)
  plant = SimPlant(env, learned_shape=models.learned_shape)
  model = dataclasses.replace(models.dynamics.for_plant(env.workspace, projection_gradient),
                              unroll=unroll)

  @functools.lru_cache(maxsize=None)
  def planning(planner: str, repair: bool, fallback: bool):
    maps = models.planner(planner, env)
    feasible = (functools.partial(waypoint_feasibility, env.cfg, planner) if repair else None)

    def plan(start: State, target: jax.Array, hyper: Hyper):
      target_wrench = maps.p2ft.predict(maps.p2ft_params, target.reshape(-1))
      ways = plan_waypoints(maps.p2ft, maps.p2ft_params, maps.f2pt, maps.f2pt_params, target,
                            start.wrench, hyper.n_waypoints, max_way, start=start.keypoints,
                            anchor=hyper.anchor, feasible=feasible,
                            target_wrench=target_wrench)
      if not fallback:
        return ways, jnp.zeros((), bool)
      give_up = path_infeasible(env.cfg, start.wrench, target_wrench, hyper.n_waypoints,
                                max_way)
      # Given up, the path is the target alone (what the episode's figures then show).
      return jnp.where(give_up, jnp.broadcast_to(target, ways.shape), ways), give_up
    return jax.jit(jax.vmap(plan, in_axes=(0, 0, None)))

  n_settings = len(settings)
  # The traced options that no setting turns on: a concrete 0 keeps their arithmetic out.
  unused = [f for f in OPTIONAL_FIELDS if not any(getattr(s, f) > 0 for s in settings)]

  @jax.jit
  def start_carry(starts: State, history: jax.Array | None = None,
                  past_actions: jax.Array | None = None) -> LoopCarry:
    # None (no leaves) for both: every start at rest, episode_init's default.
    one = jax.vmap(lambda s, h, p: episode_init(plant, s, model.history, max_horizon,
                                                history=h, past_actions=p,
                                                optimizer=optimizers))(starts, history,
                                                                       past_actions)
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n_settings,) + x.shape), one)

  @jax.jit
  def start_perturbed(starts: State, perturb: Perturbation) -> LoopCarry:
    def one(start, task, levels):
      return episode_init(plant, start, model.history, max_horizon, optimizer=optimizers,
                          perturb=levels, task=task)
    n_tasks = jax.tree_util.tree_leaves(starts)[0].shape[0]
    return jax.vmap(jax.vmap(one, in_axes=(0, 0, None)), in_axes=(None, None, 0))(
        starts, jnp.arange(n_tasks), perturb)

  def init(starts: State, targets: jax.Array, hyper: Hyper, perturb: Perturbation | None = None,
           history: jax.Array | None = None, past_actions: jax.Array | None = None):
    if (history is None) != (past_actions is None):
      raise ValueError("history and past_actions go together: a rod in motion needs both")
    if history is not None:
      if perturb is not None:
        raise ValueError("a start in motion (history) is not perturbed here: the "
                         "perturbations start their sensing at rest")
      n_tasks = np.shape(starts.ee_pose)[0]
      for name, x, shape in (("history", history, (n_tasks, model.history) + targets.shape[1:]),
                             ("past_actions", past_actions,
                              (n_tasks, model.history - 1, 3))):
        if np.shape(x) != shape:
          raise ValueError(f"{name} of shape {np.shape(x)}: expected {shape} (tasks, the "
                           "dynamics model's history, ...)")
      history, past_actions = jnp.asarray(history), jnp.asarray(past_actions)
    if perturb is None:
      carry = start_carry(starts, history, past_actions)
      seen = [starts] * n_settings
    else:
      rows = np.shape(perturb.keypoint_sigma)
      if rows != (n_settings,):
        raise ValueError(f"perturbations with leading shape {rows}: the program runs "
                         f"{n_settings} settings, one row of levels each (stack_perturbations)")
      check_computed(perturb)
      carry = start_perturbed(starts, perturb)
      # The planner starts from the wrench and shape the controller measured.
      seen = [starts.replace(keypoints=carry.obs.keypoints[i], wrench=carry.obs.wrench[i])
              for i in range(n_settings)]
    ways, gave_up = zip(*[planning(s.planner, s.repair, s.fallback_horizon > 0)(
        seen[i], targets, hyper_row(hyper, i)) for i, s in enumerate(settings)])
    if any(s.fallback_horizon > 0 for s in settings):
      carry = fall_back(carry, jnp.stack(gave_up), hyper)
    return carry, jnp.stack(ways)

  def segment(carry, way: jax.Array, hyper: Hyper):
    hyper = hyper.replace(**{f: 0.0 for f in unused})
    return episode_segment(plant, model, models.dynamics_params, carry, way, hyper,
                           n_steps=seg, max_grad_steps=max_steps, optimizer=optimizers,
                           remat=remat)

  compiled: dict = {}

  def segments(carry, way: jax.Array, hyper: Hyper):
    for f in unused:
      if np.any(np.asarray(getattr(hyper, f)) > 0):
        adjective, what = OPTIONAL_FIELDS[f]
        raise ValueError(f"{f}={np.asarray(getattr(hyper, f)).tolist()}: this program was "
                         f"built with no {adjective} setting, so it has no {what}; build it "
                         f"with the {adjective} settings")
    # One compiled segment per form of hyper: per-setting solvers, or one shared by all.
    axes = _hyper_axes(hyper)
    key = tuple(jnp.ndim(x) for x in jax.tree_util.tree_leaves(hyper))
    if key not in compiled:
      compiled[key] = jax.jit(jax.vmap(jax.vmap(segment, in_axes=(0, 0, None)),
                                       in_axes=(0, 0, axes)), donate_argnums=0)
    return compiled[key](carry, way, hyper)

  # How many programs the segment has compiled, over both forms (a resumed carry that
  # compiled it again would show here).
  segments.cache_size = lambda: sum(f._cache_size() for f in compiled.values())

  return EpisodesProgram(init, segments, seg, n_steps, max_horizon, settings, optimizers,
                         max_steps, max_way)


def shard_tasks(tree: Any, devices: list | None) -> Any:
  """Places arrays with a leading task axis (B, ...) across ``devices`` along that axis.

  XLA then partitions the vmapped closed loop by task (no communication: the tasks are
  independent). With one device, or B not divisible by the device count, the arrays stay
  where they are.
  """
  if not devices or len(devices) < 2:
    return tree
  n = len(devices)
  size = jax.tree_util.tree_leaves(tree)[0].shape[0]
  if size % n:
    return tree
  mesh = jax.sharding.Mesh(np.asarray(devices), ("tasks",))
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("tasks"))
  return jax.device_put(tree, sharding)


def run_episodes(program: EpisodesProgram, starts: State, targets: jax.Array, hyper: Hyper,
                 resume: str | Path | None = None, fingerprint: str = "",
                 log: Callable[[str], None] | None = None,
                 devices: list | None = None,
                 perturb: Perturbation | None = None,
                 outputs: tuple[str, ...] | None = None,
                 history: jax.Array | None = None,
                 past_actions: jax.Array | None = None) -> tuple[dict, list[list[float]]]:
  """Runs whole episodes segment by segment.

  Returns (numpy outputs (S, B, T, ...), the wall seconds of the segments, one list per
  invocation that ran any: each list's first includes that invocation's compile).
  ``devices`` (e.g. ``jax.local_devices()``) shards the tasks over them (:func:`shard_tasks`).
  ``perturb``: one row of perturbation levels per setting (see :class:`EpisodesProgram`);
  the fingerprint of a resumed run must cover it. ``outputs``: the per-step arrays to keep
  (e.g. ``("rmse", "keypoints")``; None: every one the loop returns), in memory and in the
  resume file, which a large perturbed run's measured keypoints would otherwise double.
  ``history`` and ``past_actions``: the starts are in motion (see :class:`EpisodesProgram`),
  e.g. where a learned policy hands the rod over (:mod:`dlom_jax.control.handover`).

  With ``resume`` (a file path) the carry, the outputs so far, the segment times and the
  devices each invocation ran on (:func:`resume_devices`) are saved there (atomically)
  after every segment, the last one included, and a later call
  with the same ``fingerprint`` continues from the last saved segment instead of starting
  again; once all segments are saved it runs none and returns what the file holds. A
  file with another fingerprint is refused. The caller deletes the file once it has
  kept the results. Of the simulator's ``mjx.Data`` the file keeps the integration state
  alone (:func:`dlom_jax.sim.derived_data_mask`; the rest, nine tenths of a paper-scale
  carry, is recomputed by the next step before it is read), so a resumed run is the
  same bit for bit.
  """
  from dlom_jax.control.mpc import check_horizon
  from dlom_jax.utils import concrete, non_finite_rows
  if resume is not None and not fingerprint:
    # Any file saved without one would match: another run's results would come back.
    raise ValueError(f"resume={str(resume)!r} without a fingerprint: name what the saved run "
                     "must match (the settings, the tasks, the models)")
  check_horizon(hyper.steps_per_waypoint, program.max_horizon)
  got = tuple(jnp.shape(targets))
  if starts is not None and got != tuple(jnp.shape(starts.keypoints)):
    raise ValueError(f"targets of shape {got}: expected (B, K, 2) = "
                     f"{tuple(jnp.shape(starts.keypoints))}, one per start, as its keypoints")
  if len(got) != 3 or got[-1] != 2:
    raise ValueError(f"targets of shape {got}: expected (B, K, 2)")
  values = concrete(targets)
  if values is not None and not np.isfinite(values).all():
    bad = non_finite_rows(values)
    raise ValueError(f"targets {bad[:5].tolist()}: not finite")
  # A program's tuple starts with its settings' own optimizers (episodes_program), so a
  # Hyper indexing a leading part of it reads the same solvers.
  mine = tuple(hyper.optimizers)
  if mine and tuple(program.optimizers[:len(mine)]) != mine:
    raise ValueError(f"the Hyper's optimizer index is into {mine}, the program runs "
                     f"{program.optimizers}: build the Hyper with program.hyper")
  # One pytree structure per program: the compiled segment's in_axes were built from the
  # first Hyper it saw, static fields included.
  hyper = hyper.replace(optimizers=tuple(program.optimizers))
  # A Hyper built by hand rather than by program.hyper: past these static sizes the plan
  # would silently lose its target, the fallback its horizon, the solver its steps (cut
  # to the bound) or the optimizer index its solver (clamped to the tuple's last).
  for name, most in (("n_waypoints", program.max_waypoints),
                     ("fallback_horizon", program.max_horizon),
                     ("grad_steps", program.max_grad_steps),
                     ("optimizer", len(program.optimizers) - 1)):
    values = concrete(getattr(hyper, name))
    if most < 0 or (name == "grad_steps" and not most):
      continue  # a program built without that bound
    if values is not None and values.size and values.max() > most:
      raise ValueError(f"{name}={values.tolist()} exceeds the program's {most}: build the "
                       f"program with settings that need as many, and the Hyper with "
                       "program.hyper")
  starts, targets = shard_tasks((starts, targets), devices)
  carry, way = program.init(starts, targets, hyper, perturb, history=history,
                            past_actions=past_actions)
  paths, treedef = jax.tree_util.tree_flatten_with_path(carry)
  names = [carry_key(p) for p, _ in paths]
  leaves = [x for _, x in paths]
  # A fresh carry and one read back from the file are both committed to the init's
  # placement: otherwise the segment's signature would differ on resuming, compiling it
  # again (and missing the persistent cache).
  shardings = [x.sharding for x in leaves]
  leaves = [jax.device_put(x, s) for x, s in zip(leaves, shardings)]
  carry = jax.tree_util.tree_unflatten(treedef, leaves)
  derived = jax.tree_util.tree_leaves(derived_data_mask(carry))
  outs: list[dict] = []
  invocations: list[list[float]] = []
  ran_on: list[str] = []
  here = _device_kind(shardings[0].device_set)
  done = 0
  resume = Path(resume) if resume is not None else None
  if resume is not None and resume.exists():
    with np.load(resume) as z:
      saved = str(z["fingerprint"])
      if saved != fingerprint:
        raise ValueError(f"{resume}: saved by a different run (fingerprint {saved[:12]} != "
                         f"{fingerprint[:12]}); delete it to start again")
      done = int(z["done"])
      missing = [n for n, d in zip(names, derived) if not d and n not in z.files]
      if missing:
        raise ValueError(f"{resume}: its carry lacks {missing[:3]} (written by another version "
                         "of the closed loop); delete it to start again")
      # A field the file leaves out is one the next step recomputes: the fresh carry's
      # value only fills its place (files that kept every field still read as before).
      carry = jax.tree_util.tree_unflatten(
          treedef, [jax.device_put(z[n], s) if n in z.files else x
                    for n, s, x in zip(names, shardings, leaves)])
      saved_out = {k.split("/", 1)[1] for k in z.files if k.startswith("out/")}
      keys = sorted(saved_out & set(outputs) if outputs else saved_out)
      if done and outputs and set(outputs) - set(keys):
        raise ValueError(f"{resume}: saved without the outputs {sorted(set(outputs) - set(keys))}"
                         "; delete it to start again")
      outs = [{k: z[f"out/{k}"] for k in keys}] if done else []
      invocations = json.loads(str(z["segment_s"])) if "segment_s" in z.files else []
      ran_on = _saved_devices(z)
    if log:
      log(f"resuming at control step {done} of {program.n_steps} from {resume}")
  seconds: list[float] = []
  while done < program.n_steps:
    t0 = time.perf_counter()
    carry, out = program.segment(carry, way, hyper)
    out = to_numpy(jax.block_until_ready(out))
    if outputs is not None:
      missing = set(outputs) - set(out)
      if missing:
        raise ValueError(f"outputs {sorted(missing)}: the loop returns only {sorted(out)}")
      out = {k: out[k] for k in outputs}
    outs.append(out)
    done += program.segment_steps
    seconds.append(time.perf_counter() - t0)
    if resume is not None:
      joined = {k: np.concatenate([o[k] for o in outs], axis=2) for k in outs[0]}
      outs = [joined]
      arrays = {n: np.asarray(x) for n, x, d in zip(names, jax.tree_util.tree_leaves(carry),
                                                    derived) if not d}
      arrays.update({f"out/{k}": v for k, v in joined.items()})
      # The settings too, read by whoever analyses the file (headroom.extract_stalled
      # needs each setting's waypoint count); resuming checks the fingerprint instead.
      arrays.update({"hyper/" + jax.tree_util.keystr(p).lstrip("."): np.asarray(x)
                     for p, x in jax.tree_util.tree_flatten_with_path(hyper)[0]})
      with atomic_file(resume, "wb") as f:
        np.savez(f, fingerprint=np.asarray(fingerprint), done=np.asarray(done),
                 segment_s=np.asarray(json.dumps(invocations + [seconds])),
                 segment_devices=np.asarray(json.dumps(ran_on + [here])), **arrays)
    if log:
      log(f"control steps {done}/{program.n_steps} in {seconds[-1]:.1f} s")
  if seconds:
    invocations.append(seconds)
  result = {k: np.concatenate([o[k] for o in outs], axis=2) for k in outs[0]}
  result["unstable"] = np.asarray(carry.plant.unstable)
  result["waypoints"] = np.asarray(way)
  return result, invocations


def carry_key(path) -> str:
  """The resume file's name of one carry leaf, e.g. ``carry/plant.ee_pose``."""
  return "carry/" + jax.tree_util.keystr(path).lstrip(".")


def _device_kind(devices) -> str:
  """'<count> x <kind>' of the devices that hold a run's tasks, e.g. '1 x cpu'."""
  devices = sorted(devices, key=lambda d: d.id)
  return f"{len(devices)} x {devices[0].device_kind}"


def resume_devices(resume: str | Path) -> list[str]:
  """The devices that ran each invocation saved in a :func:`run_episodes` resume file, in
  the order of its segment times: a run resumed on another machine records both."""
  with np.load(resume) as z:
    return _saved_devices(z)


def _saved_devices(z) -> list[str]:
  n = len(json.loads(str(z["segment_s"]))) if "segment_s" in z.files else 0
  # A file from before the devices were kept: as many unknowns as segment-time lists.
  return json.loads(str(z["segment_devices"])) if "segment_devices" in z.files else ["unknown"] * n


def run_task(env: DLOEnv, models: Models, cc: ControlConfig, start: State, target: Any,
             strategy: str = "hybrid") -> dict:
  """One episode of a named strategy from ``start`` toward ``target`` (K, 2).

  The convenience entry for a single task: validates the target
  (:func:`dlom_jax.control.tasks.check_target`) and returns numpy per-step arrays
  (see ``run_episode``) plus ``waypoints``. Batches belong in :func:`episodes_program`.
  ``cc.perturb``, when any of it is on, perturbs the episode.
  """
  from dlom_jax.control.tasks import check_target

  target = jnp.asarray(check_target(env.cfg, target))
  check_models(models, env.cfg.n_keypoints)
  if not isinstance(start, State):
    raise TypeError(f"start is a {type(start).__name__}: pass one simulator State (env.reset(), "
                    "env.equilibrium(pose) or a suite's start_states(env) indexed by task)")
  if np.shape(start.ee_pose) != (3,):
    raise ValueError(f"start holds a batch of states (ee_pose of shape "
                     f"{np.shape(start.ee_pose)}); run_task runs one task: index the batch, "
                     "or run batches through episodes_program")
  setting = strategy_setting(strategy, cc)
  if setting.n_waypoints > 1 and setting.planner != "exact":
    # Planned inside jit, where a learned map cannot check its input: check here.
    maps = models.planner(setting.planner, env)
    maps.f2pt.check_input(np.asarray(start.wrench))
    maps.p2ft.check_input(np.asarray(target).reshape(-1))
  program = episodes_program(env, models, [setting], n_steps=cc.n_steps,
                             remat=cc.remat, unroll=cc.unroll,
                             projection_gradient=cc.projection_gradient)
  starts = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], start)
  perturb = (stack_perturbations([cc.perturb], env.cfg.n_keypoints) if cc.perturb.active
             else None)
  out, _ = run_episodes(program, starts, target[None], stack_settings([setting]),
                        perturb=perturb)
  out = {k: v[0, 0] for k, v in out.items()}
  if out["unstable"]:
    finite = np.isfinite(out["rmse"])
    why = ("the weld to the gripper tore" if finite.all()
           else f"non-finite state from control step {int(np.argmin(finite)) + 1}")
    raise SimulationError(f"{strategy}: the simulator became unstable during the episode ({why})")
  return out


def check_models(models: Models, n_keypoints: int) -> None:
  """Refuses models whose keypoint count is not the simulator's ``n_keypoints``."""
  pairs = [("dynamics model", models.dynamics.n_keypoints)]
  for name, m in (("P2FT", models.p2ft), ("F2PT", models.f2pt)):
    pairs.append((name, m.in_dim // 2 if name == "P2FT" else int(m.y_stats.mean.size) // 2))
  if models.static is not None:
    pairs.append(("static P2FT", models.static.p2ft.in_dim // 2))
    pairs.append(("static F2PT", int(models.static.f2pt.y_stats.mean.size) // 2))
  for name, k in pairs:
    if k != n_keypoints:
      raise ValueError(f"the {name} has {k} keypoints; the simulator's rod has sim.n_keypoints="
                       f"{n_keypoints}: load models trained on this preset's data")


def policy_observation(sim: Any, target: jax.Array, include_wrench: bool = True,
                       clamped_keypoint: bool = True, known_clamp: bool = False) -> jax.Array:
  """A goal-conditioned policy's input: [keypoints (2K), target (2K), wrench (3, optional)]
  of ``sim``, a simulator State or a closed-loop Observation (what the policy measured).
  ``clamped_keypoint`` false leaves out keypoint 0 of both shapes, the clamped end, which
  never moves (2K - 2 each; ``ppo.observe_clamped_keypoint``). ``known_clamp`` puts the
  target's keypoint 0 in place of the measured one: the clamped end is the same point in
  every shape of the rod, so only the sensing noise on it changes
  (``ppo.known_clamped_keypoint``)."""
  keypoints = sim.keypoints
  if known_clamp:
    if not clamped_keypoint:
      raise ValueError("known_clamp=True with clamped_keypoint=False: the known clamped "
                       "keypoint replaces one that the observation leaves out")
    keypoints = jnp.asarray(keypoints).at[0].set(target[0])
  first = 0 if clamped_keypoint else 1
  parts = [keypoints[first:].reshape(-1), target[first:].reshape(-1)]
  return jnp.concatenate(parts + ([sim.wrench] if include_wrench else []))


def policy_inputs(ppo: Any) -> dict:
  """``ppo``'s (a :class:`~dlom_jax.config.PPOConfig`) choice of observation, as the keyword
  arguments of :func:`policy_observation` and of the policy's episodes."""
  return {"include_wrench": ppo.include_wrench, "clamped_keypoint": ppo.observe_clamped_keypoint,
          "known_clamp": ppo.known_clamped_keypoint}


def run_policy_episode(env: DLOEnv, policy: Callable[[jax.Array], jax.Array], start: State,
                       target: jax.Array, n_steps: int, include_wrench: bool = True,
                       clamped_keypoint: bool = True,
                       perturb: Perturbation | None = None, task: jax.Array | int = 0,
                       learned_shape: Callable[[jax.Array], jax.Array] | None = None,
                       known_clamp: bool = False) -> dict:
  """A learned policy's episode with the MPC's ``run_episode`` outputs that a policy has:
  per step (T, ...) ``rmse``, ``keypoints``, ``actions`` and ``wrench``, and ``unstable``;
  it plans no waypoints, so there is no ``waypoint`` or ``predicted``.

  ``policy(observation) -> u`` (3,) in m/s and rad/s, clipped to u_max by the simulator;
  the observation is :func:`policy_observation` (``include_wrench``, ``clamped_keypoint``
  and ``known_clamp`` are its options: :func:`policy_inputs`). ``perturb`` (one row of levels,
  :mod:`dlom_jax.control.perturbations`) perturbs it as it does the MPC's closed loop: the
  test rod, delayed commands, and the policy's keypoints and wrench measured through the
  noise, occlusion and the estimate of missing keypoints; ``task`` indexes the draws
  (:func:`dlom_jax.control.perturbations.episode_key`); ``learned_shape`` serves the
  ``f2pt`` estimate (:meth:`Models.learned_shape`). The outputs are the true rod's.
  """
  final, out = run_policy_steps(env, policy, start, target, n_steps, include_wrench,
                                clamped_keypoint, perturb, task, learned_shape, known_clamp)
  out["unstable"] = final.unstable
  return out


def run_policy_steps(env: DLOEnv, policy: Callable[[jax.Array], jax.Array], start: State,
                     target: jax.Array, n_steps: int, include_wrench: bool = True,
                     clamped_keypoint: bool = True, perturb: Perturbation | None = None,
                     task: jax.Array | int = 0,
                     learned_shape: Callable[[jax.Array], jax.Array] | None = None,
                     known_clamp: bool = False) -> tuple[State, dict]:
  """:func:`run_policy_episode`'s ``n_steps`` control steps: (the simulator's state after
  the last, the per-step arrays without ``unstable``), so that another controller can go
  on from where the policy left the rod (:mod:`dlom_jax.control.handover`)."""
  plant, start, sensing, obs = perturbed_start(SimPlant(env, learned_shape=learned_shape),
                                               start, perturb, task)

  def step(carry, _):
    sim, obs, sensing = carry
    u = policy(policy_observation(obs, target, include_wrench, clamped_keypoint, known_clamp))
    sim, _, obs, sensing = perturbed_step(plant, sim, u, sensing)
    out = {"rmse": shape_rmse(sim.keypoints, target), "keypoints": sim.keypoints,
           "actions": sim.applied_u, "wrench": sim.wrench}
    return (sim, obs, sensing), out

  (final, _, _), out = jax.lax.scan(step, (start, obs, sensing), None, length=n_steps)
  return final, out


def to_numpy(tree: Any) -> Any:
  return jax.tree_util.tree_map(np.asarray, tree)
