"""Shape-control strategies by name, and the one program that runs them over task batches.

* ``hybrid``: the paper's hybrid force-position strategy. P2FT maps the target to a
  wrench, waypoints are interpolated in force space from the sensed wrench and F2PT
  maps them back to shapes (:func:`dlom_jax.control.planner.plan_waypoints`); the
  gradient MPC tracks them in turn, ``steps_per_waypoint`` steps each at most.
* ``hybrid_anchored`` (ours): ``hybrid`` with the planner's end-point correction of
  F2PT's error (``anchor``; see :mod:`dlom_jax.control.planner`).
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
import json
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax.config import STRATEGY_NAMES, ControlConfig
from dlom_jax.control.closed_loop import Hyper, episode_init, episode_segment, shape_rmse
from dlom_jax.control.planner import plan_waypoints
from dlom_jax.models.dynamics import DynamicsModel
from dlom_jax.models.representation import RepresentationModel
from dlom_jax.sim import DLOEnv, SimulationError
from dlom_jax.sim.env import State
from dlom_jax.utils import atomic_file


@dataclasses.dataclass(frozen=True)
class Setting:
  """One row of MPC hyperparameters (host-side); see :class:`Hyper`."""

  label: str
  learning_rate: float
  grad_steps: int
  n_waypoints: int
  steps_per_waypoint: int
  switch_tol: float
  anchor: float = 0.0  # the planner's end-point correction (0: the paper's planner)


def strategy_setting(name: str, cc: ControlConfig) -> Setting:
  """The named strategy's setting under ``cc`` (one of config.STRATEGY_NAMES).

  ``p_mpc_short`` is position-only MPC over Hybrid's horizon ``steps_per_waypoint``,
  which starts again when it runs out, where ``p_mpc`` plans over ``p_mpc_horizon``.
  """
  if name in ("hybrid", "hybrid_anchored"):
    return Setting(name, cc.learning_rate, cc.grad_steps, cc.n_waypoints, cc.steps_per_waypoint,
                   cc.switch_tol, anchor=float(name == "hybrid_anchored"))
  if name == "p_mpc":
    return Setting(name, cc.learning_rate, cc.grad_steps, 1, cc.p_mpc_horizon, 0.0)
  if name == "p_mpc_short":
    return Setting(name, cc.learning_rate, cc.grad_steps, 1, cc.steps_per_waypoint, 0.0)
  raise ValueError(f"strategy {name!r}: choose one of {STRATEGY_NAMES}; "
                   "learned policies run through run_policy_episode")


def stack_settings(settings: list[Setting]) -> Hyper:
  """The settings as one Hyper with a leading axis (S,)."""
  return Hyper(
      learning_rate=jnp.asarray([s.learning_rate for s in settings], jnp.float32),
      grad_steps=jnp.asarray([s.grad_steps for s in settings], jnp.int32),
      steps_per_waypoint=jnp.asarray([s.steps_per_waypoint for s in settings], jnp.int32),
      switch_tol=jnp.asarray([s.switch_tol for s in settings], jnp.float32),
      n_waypoints=jnp.asarray([s.n_waypoints for s in settings], jnp.int32),
      anchor=jnp.asarray([s.anchor for s in settings], jnp.float32))


@dataclasses.dataclass(frozen=True)
class Models:
  """The learned models a strategy needs, with their parameters."""

  dynamics: DynamicsModel
  dynamics_params: Any
  p2ft: RepresentationModel
  p2ft_params: Any
  f2pt: RepresentationModel
  f2pt_params: Any


@dataclasses.dataclass(frozen=True)
class EpisodesProgram:
  """Jitted closed-loop programs over S settings x B tasks, run in segments.

  ``init(starts, targets, hyper) -> (carry, waypoints)`` plans the waypoints;
  ``segment(carry, waypoints, hyper) -> (carry, out)`` advances every episode by
  ``segment_steps`` control steps. ``starts`` is a State with a leading (B,) axis,
  ``targets`` (B, K, 2), ``hyper`` from :func:`stack_settings`; every output gains
  leading axes (S, B). One compiled segment serves the whole episode.
  """

  init: Callable
  segment: Callable
  segment_steps: int
  n_steps: int


def episodes_program(env: DLOEnv, models: Models, settings: list[Setting], *, n_steps: int,
                     segment_steps: int | None = None, optimizer: str = "sgd",
                     max_tension: float = 0.0) -> EpisodesProgram:
  """Builds the programs; the static sizes (longest horizon, most gradient steps and
  waypoints) are the maxima over ``settings``. ``segment_steps`` must divide ``n_steps``;
  ``max_tension`` > 0 turns on the closed loop's tension guard."""
  seg = n_steps if segment_steps is None else segment_steps
  if seg < 1 or n_steps % seg:
    raise ValueError(f"segment_steps={segment_steps} must divide n_steps={n_steps}")
  max_horizon = max(s.steps_per_waypoint for s in settings)
  max_steps = max(s.grad_steps for s in settings)
  max_way = max(s.n_waypoints for s in settings)

  def init(start: State, target: jax.Array, hyper: Hyper):
    way = plan_waypoints(models.p2ft, models.p2ft_params, models.f2pt, models.f2pt_params,
                         target, start.wrench, hyper.n_waypoints, max_way,
                         start=start.keypoints, anchor=hyper.anchor)
    return episode_init(models.dynamics, start, max_horizon), way

  def segment(carry, way: jax.Array, hyper: Hyper):
    return episode_segment(env, models.dynamics, models.dynamics_params, carry, way, hyper,
                           n_steps=seg, max_horizon=max_horizon, max_grad_steps=max_steps,
                           optimizer=optimizer, max_tension=max_tension)

  init_b = jax.vmap(jax.vmap(init, in_axes=(0, 0, None)), in_axes=(None, None, 0))
  seg_b = jax.vmap(jax.vmap(segment, in_axes=(0, 0, None)), in_axes=(0, 0, 0))
  return EpisodesProgram(jax.jit(init_b), jax.jit(seg_b, donate_argnums=0), seg, n_steps)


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
                 devices: list | None = None) -> tuple[dict, list[list[float]]]:
  """Runs whole episodes segment by segment.

  Returns (numpy outputs (S, B, T, ...), the wall seconds of the segments, one list per
  invocation that ran any: each list's first includes that invocation's compile).
  ``devices`` (e.g. ``jax.local_devices()``) shards the tasks over them (:func:`shard_tasks`).

  With ``resume`` (a file path) the carry, the outputs so far, the segment times and the
  devices each invocation ran on (:func:`resume_devices`) are saved there (atomically)
  after every segment, the last one included, and a later call
  with the same ``fingerprint`` continues from the last saved segment instead of starting
  again; once all segments are saved it runs none and returns what the file holds. A
  file with another fingerprint is refused. The caller deletes the file once it has
  kept the results.
  """
  starts, targets = shard_tasks((starts, targets), devices)
  carry, way = program.init(starts, targets, hyper)
  leaves, treedef = jax.tree_util.tree_flatten(carry)
  # A fresh carry and one read back from the file are both committed to the init's
  # placement: otherwise the segment's signature would differ on resuming, compiling it
  # again (and missing the persistent cache).
  shardings = [x.sharding for x in leaves]
  carry = jax.tree_util.tree_unflatten(
      treedef, [jax.device_put(x, s) for x, s in zip(leaves, shardings)])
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
      carry = jax.tree_util.tree_unflatten(
          treedef, [jax.device_put(z[f"carry_{i}"], s) for i, s in enumerate(shardings)])
      keys = sorted({k.split("/", 1)[1] for k in z.files if k.startswith("out/")})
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
    outs.append(out)
    done += program.segment_steps
    seconds.append(time.perf_counter() - t0)
    if resume is not None:
      joined = {k: np.concatenate([o[k] for o in outs], axis=2) for k in outs[0]}
      outs = [joined]
      arrays = {f"carry_{i}": np.asarray(x)
                for i, x in enumerate(jax.tree_util.tree_leaves(carry))}
      arrays.update({f"out/{k}": v for k, v in joined.items()})
      with atomic_file(resume, "wb") as f:
        np.savez(f, fingerprint=np.asarray(fingerprint), done=np.asarray(done),
                 segment_s=np.asarray(json.dumps(invocations + [seconds])),
                 segment_devices=np.asarray(json.dumps(ran_on + [here])), **arrays)
    if log:
      log(f"control steps {done}/{program.n_steps} in {seconds[-1]:.1f} s")
  if seconds:
    invocations.append(seconds)
  result = {k: np.concatenate([o[k] for o in outs], axis=2) for k in outs[0]}
  result["unstable"] = np.asarray(carry[0].unstable)
  result["waypoints"] = np.asarray(way)
  return result, invocations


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
  """
  from dlom_jax.control.tasks import check_target

  target = jnp.asarray(check_target(env.cfg, target))
  setting = strategy_setting(strategy, cc)
  program = episodes_program(env, models, [setting], n_steps=cc.n_steps, optimizer=cc.optimizer,
                             max_tension=cc.max_tension)
  starts = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], start)
  out, _ = run_episodes(program, starts, target[None], stack_settings([setting]))
  out = {k: v[0, 0] for k, v in out.items()}
  if out["unstable"]:
    finite = np.isfinite(out["rmse"])
    why = ("the weld to the gripper tore" if finite.all()
           else f"non-finite state from control step {int(np.argmin(finite)) + 1}")
    raise SimulationError(f"{strategy}: the simulator became unstable during the episode ({why})")
  return out


def policy_observation(sim: State, target: jax.Array, include_wrench: bool = True) -> jax.Array:
  """A goal-conditioned policy's input: [keypoints (2K), target (2K), wrench (3, optional)]."""
  parts = [sim.keypoints.reshape(-1), target.reshape(-1)]
  return jnp.concatenate(parts + ([sim.wrench] if include_wrench else []))


def run_policy_episode(env: DLOEnv, policy: Callable[[jax.Array], jax.Array], start: State,
                       target: jax.Array, n_steps: int, include_wrench: bool = True) -> dict:
  """A learned policy's episode with the same outputs as the MPC's ``run_episode``.

  ``policy(observation) -> u`` (3,) in m/s and rad/s, clipped to u_max by the simulator;
  the observation is :func:`policy_observation`.
  """
  def step(sim, _):
    sim = env.step(sim, policy(policy_observation(sim, target, include_wrench)))
    out = {"rmse": shape_rmse(sim.keypoints, target), "keypoints": sim.keypoints,
           "actions": sim.applied_u}
    return sim, out

  final, out = jax.lax.scan(step, start, None, length=n_steps)
  out["unstable"] = final.unstable
  return out


def to_numpy(tree: Any) -> Any:
  return jax.tree_util.tree_map(np.asarray, tree)
