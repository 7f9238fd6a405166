"""Policy first, MPC to finish: a learned policy drives the rod for the first
``control.handover.steps`` control steps, then an MPC strategy takes the episode over from
where the policy left the rod.

Why: on the extended suite's 80 large tasks the committed runs of PPO and of
``p_mpc_short`` (Adam) fail on different tasks. Nine fail for both, three for the MPC
alone and seven for PPO alone, and in seven of the nine that both fail PPO ends 10-29 mm
from the target where the MPC ends 46-154 mm from it (per-episode outcomes of
``results/robustness_ppo/robustness.json`` and ``results/robustness_tension_guard_levels.json``,
whose guard changed no outcome). The policy crosses long distances that trap the MPC's
short horizon, and the MPC settles the last millimetres that the policy leaves.

The MPC starts from the policy's last state as a rod in motion: its dynamics model reads
the last H measured shapes and commands of the policy's steps (:func:`handover_history`),
not a rod at rest. Perturbations are not run here: their sensing state (delays, held
keypoints) would have to pass from one controller to the other.

:func:`handover_episodes` runs the episodes; :func:`handover_study` runs them on the
committed suites with the policy alone and the MPC alone beside them, and writes
``handover.json``. ``python -m experiments.handover`` is its command line.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import statistics
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax import cli, config as config_lib
from dlom_jax.control import metrics, tasks as tasks_lib
from dlom_jax.control.benchmark import episodes_fingerprint, load_study_inputs
from dlom_jax.control.robustness import suite_outcomes
from dlom_jax.control.strategies import (Models, Setting, episodes_program, policy_inputs,
                                         run_episodes, run_policy_steps, strategy_setting,
                                         to_numpy)
from dlom_jax.sim import DLOEnv
from dlom_jax.sim.env import State
from dlom_jax.utils import provenance, write_json

Policy = Callable[[jax.Array], jax.Array]
KEYS = ("rmse", "keypoints", "actions", "wrench")


def handover_history(start_keypoints: np.ndarray, keypoints: np.ndarray,
                     actions: np.ndarray, history: int) -> tuple[np.ndarray, np.ndarray]:
  """What the MPC's dynamics model reads of the policy's steps: (the last ``history``
  shapes (B, H, K, 2), the current one last; the last H - 1 applied commands (B, H - 1, 3),
  the one that led to the current shape last). ``start_keypoints`` (B, K, 2) and the
  policy's per-step ``keypoints`` (B, T, K, 2) and ``actions`` (B, T, 3); with T < H the
  rod was at rest before the start (its shape repeated, zero commands), as
  :func:`dlom_jax.control.closed_loop.episode_init` assumes of every start."""
  start, keypoints, acts = (np.asarray(x) for x in (start_keypoints, keypoints, actions))
  if history < 1:
    raise ValueError(f"history={history}: the dynamics model reads at least one shape")
  if (keypoints.shape[:1] != start.shape[:1] or keypoints.shape[2:] != start.shape[1:]
      or acts.shape[:2] != keypoints.shape[:2] or acts.shape[2:] != (3,)):
    raise ValueError(f"start_keypoints {start.shape}, keypoints {keypoints.shape} and actions "
                     f"{acts.shape}: expected (B, K, 2), (B, T, K, 2) and (B, T, 3)")
  shapes = np.concatenate([np.repeat(start[:, None], history, axis=1), keypoints],
                          axis=1)[:, -history:]
  commands = np.concatenate([np.zeros((acts.shape[0], history - 1, 3), acts.dtype), acts],
                            axis=1)[:, acts.shape[1]:]
  return shapes, commands


@dataclasses.dataclass(frozen=True)
class HandoverRun:
  """The programs of a handover run: the policy's steps and the MPC's closed loop."""

  policy_steps: Callable  # (starts (B,), targets (B, K, 2)) -> (final states, outputs)
  program: object  # EpisodesProgram of the MPC over the whole episode
  setting: Setting  # the MPC's
  steps: int  # the policy's control steps
  history: int  # H, the shapes the MPC's dynamics model reads


def handover_programs(env: DLOEnv, models: Models, setting: Setting, policy: Policy,
                      cfg: config_lib.Config, steps: int,
                      alone: Setting | None = None) -> HandoverRun:
  """The jitted programs of :func:`handover_episodes`. The MPC's program runs the whole
  episode (the MPC alone) or its last ``n_steps - steps`` (after the policy) with one
  compiled segment; the policy's program runs ``steps`` control steps, called again from
  where it stopped for the policy alone when that is half the episode. ``setting``'s
  time budget must fit the MPC's part: its waypoints' ``n_waypoints * steps_per_waypoint``
  control steps at most ``n_steps - steps`` (see :func:`handover_setting`). ``alone``: the
  strategy's own setting, which the same program runs over the whole episode (its plan
  buffer holds the longer horizon of the two)."""
  cc = cfg.control
  if not 1 <= steps < cc.n_steps or (cc.n_steps - steps) % cc.segment_steps:
    raise ValueError(f"steps={steps}: need 1 <= steps < control.n_steps={cc.n_steps}, and "
                     f"control.segment_steps={cc.segment_steps} must divide n_steps - steps")
  budget = setting.n_waypoints * setting.steps_per_waypoint
  if budget > cc.n_steps - steps:
    raise ValueError(f"setting {setting.label!r}: its {setting.n_waypoints} waypoint(s) of "
                     f"{setting.steps_per_waypoint} steps take {budget} control steps, more "
                     f"than the {cc.n_steps - steps} left after the policy's {steps}")
  sizes = setting if alone is None or alone.plan_buffer <= setting.plan_buffer else alone
  program = episodes_program(env, models, [sizes], n_steps=cc.n_steps,
                             segment_steps=cc.segment_steps, remat=cc.remat, unroll=cc.unroll,
                             projection_gradient=cc.projection_gradient)
  return HandoverRun(policy_program(env, policy, cfg, steps), program, setting, steps,
                     models.dynamics.history)


def policy_program(env: DLOEnv, policy: Policy, cfg: config_lib.Config, n_steps: int):
  """The policy's ``n_steps`` control steps over a batch, jitted: (starts (B,), targets (B,
  K, 2)) -> (final states, per-step arrays), with ``ppo``'s observation."""
  return jax.jit(jax.vmap(lambda s, t: run_policy_steps(
      env, policy, s, t, n_steps, **policy_inputs(cfg.ppo))))


def handover_setting(cfg: config_lib.Config) -> Setting:
  """``control.handover``'s MPC setting. Position-only MPC over one horizon (``p_mpc``)
  plans over what is left of the episode after the policy, as it plans over the whole
  episode from a start; a Hybrid whose waypoints' time budget does not fit what is left
  is refused by :func:`handover_programs`."""
  hc, cc = cfg.control.handover, cfg.control
  setting = strategy_setting(hc.strategy, cc, hc.solver)
  if setting.n_waypoints == 1:
    setting = dataclasses.replace(
        setting, steps_per_waypoint=min(setting.steps_per_waypoint, cc.n_steps - hc.steps))
  if setting.fallback_horizon:  # its position-only horizon, likewise
    setting = dataclasses.replace(
        setting, fallback_horizon=min(setting.fallback_horizon, cc.n_steps - hc.steps))
  return setting


def handover_episodes(run: HandoverRun, starts: State, targets: jax.Array,
                      resume: Path | None = None, fingerprint: str = "",
                      log=None) -> tuple[dict, dict]:
  """The policy's ``run.steps`` control steps from ``starts`` (B,) toward ``targets``
  (B, K, 2), then the MPC's ``n_steps - run.steps`` from where it left each rod. Returns
  (numpy per-step arrays over the whole episode, ``rmse`` (B, T), ``keypoints`` (B, T, K,
  2), ``actions`` (B, T, 3), ``wrench`` (B, T, 3), and ``unstable`` (B,), either part's;
  the wall seconds of each part, compile included unless an earlier call compiled it).
  ``resume``: the MPC part's resume file (:func:`dlom_jax.control.strategies.run_episodes`),
  whose ``fingerprint`` must cover the policy's parameters and ``run.steps``."""
  if resume is not None and not fingerprint:
    raise ValueError("resume without a fingerprint: name what the saved MPC part must match "
                     "(the policy, run.steps, the setting and the tasks)")
  program = run.program
  t0 = time.perf_counter()
  final, first = run.policy_steps(starts, targets)
  first = to_numpy(jax.block_until_ready(first))
  t1 = time.perf_counter()
  shapes, commands = handover_history(np.asarray(starts.keypoints), first["keypoints"],
                                      first["actions"], run.history)
  rest = dataclasses.replace(program, n_steps=program.n_steps - run.steps)
  resumed = resume is not None and Path(resume).exists()
  second, _ = run_episodes(rest, final, targets, program.hyper([run.setting]), resume=resume,
                           fingerprint=fingerprint, log=log, outputs=KEYS, history=shapes,
                           past_actions=commands)
  t2 = time.perf_counter()
  out = {k: np.concatenate([first[k], second[k][0]], axis=1) for k in KEYS}
  out["unstable"] = np.asarray(final.unstable) | second["unstable"][0]
  return out, {"policy_s": t1 - t0, "mpc_s": t2 - t1, "mpc_resumed": resumed}


def checkpoint_digest(path: str | Path) -> str:
  """SHA-256 over a checkpoint directory's files (names and bytes): what a resumed run's
  policy must match, since checkpoints are named by their step count alone."""
  path = Path(path)
  h = hashlib.sha256()
  for f in sorted(p for p in path.rglob("*") if p.is_file()):
    h.update(str(f.relative_to(path)).encode())
    h.update(f.read_bytes())
  return h.hexdigest()


def handover_fingerprint(base: str, steps: int, checkpoint: str | Path, ppo_cfg: Any) -> str:
  """What a resumed handover's saved MPC part must match: ``base`` (the MPC episodes'
  :func:`~dlom_jax.control.benchmark.episodes_fingerprint`), the policy's ``steps``, its
  checkpoint's files and what it reads (``ppo_cfg``'s observation, :func:`policy_inputs`),
  which together decide where the policy leaves the rod."""
  h = hashlib.sha256(f"{base}|handover|{steps}|".encode())
  h.update(checkpoint_digest(checkpoint).encode())
  h.update(json.dumps(policy_inputs(ppo_cfg), sort_keys=True).encode())
  return h.hexdigest()


def policy_alone(env: DLOEnv, run: HandoverRun, policy: Policy, starts: State,
                 targets: jax.Array, cfg: config_lib.Config) -> dict:
  """The policy over the whole episode, as numpy per-step arrays (:func:`handover_episodes`'
  keys): the handover's own policy program twice where ``run.steps`` is half the episode,
  else one program of the whole episode."""
  n = cfg.control.n_steps
  if 2 * run.steps == n:
    final, first = run.policy_steps(starts, targets)
    final, second = run.policy_steps(final, targets)
    out = {k: np.concatenate([np.asarray(first[k]), np.asarray(second[k])], axis=1)
           for k in KEYS}
  else:
    final, out = policy_program(env, policy, cfg, n)(starts, targets)
    out = to_numpy(out)
  out["unstable"] = np.asarray(final.unstable)
  return out


def handover_study(cfg: config_lib.Config, workdir: str | Path, tasks_path: str | Path,
                   policy_dir: str | Path, transformers_dir=None, dynamics_dir=None,
                   static_dir=None, log=print) -> dict:
  """The handover of ``control.handover`` on the committed suites, with the policy alone and
  the MPC strategy alone beside it (``baselines``), all on the same tasks in one run.
  Writes ``workdir/handover.json`` (and the resolved ``config.json``); returns it."""
  from dlom_jax.rl import ppo

  hc = cfg.control.handover
  workdir = Path(workdir)
  setting = handover_setting(cfg)
  models, suites, dirs = load_study_inputs(cfg, tasks_path, hc.suites, hc.large_only,
                                           setting.planner == "static", transformers_dir,
                                           dynamics_dir, static_dir)
  policy = ppo.load_policy(policy_dir, cfg)
  dirs = {**dirs, "ppo": str(ppo.latest_checkpoint(policy_dir))}
  cli.write_config(cfg, workdir)  # once the inputs are read: a refused run changes nothing
  env = DLOEnv(cfg.sim)
  alone = strategy_setting(hc.strategy, cfg.control, hc.solver)
  run = handover_programs(env, models, setting, policy, cfg, hc.steps, alone)
  joined = tasks_lib.join_suites(suites)
  starts, targets = joined.start_states(env), jnp.asarray(joined.target_keypoints)
  base = episodes_fingerprint([setting], joined, cfg, models)
  fingerprint = handover_fingerprint(base, hc.steps, ppo.latest_checkpoint(policy_dir), cfg.ppo)
  label = f"rl>{hc.strategy}"
  outs, timing = {}, {}
  outs[label], timing[label] = handover_episodes(
      run, starts, targets, resume=workdir / "handover.resume.npz", fingerprint=fingerprint,
      log=log)
  if hc.baselines:
    t0 = time.perf_counter()
    outs["rl"] = policy_alone(env, run, policy, starts, targets, cfg)
    timing["rl"] = {"wall_s": time.perf_counter() - t0}
    t0 = time.perf_counter()
    mpc, invocations = run_episodes(run.program, starts, targets, run.program.hyper([alone]),
                                    resume=workdir / "mpc.resume.npz",
                                    fingerprint=episodes_fingerprint([alone], joined, cfg,
                                                                     models),
                                    log=log, outputs=KEYS)
    outs[hc.strategy] = {**{k: mpc[k][0] for k in KEYS}, "unstable": mpc["unstable"][0]}
    steady = [x for inv in invocations for x in inv[1:]]
    timing[hc.strategy] = {"wall_s": time.perf_counter() - t0, "segment_s": invocations,
                           "ms_per_control_step": (1e3 * statistics.median(steady)
                                                   / cfg.control.segment_steps
                                                   if steady else None)}
  slices = tasks_lib.suite_slices(suites)
  rows = []
  for name, out in outs.items():
    m = metrics.episode_metrics(out["rmse"], out["keypoints"], out["actions"],
                                joined.start_keypoints, cfg.sim, cfg.control, out["unstable"],
                                wrench=out["wrench"])
    rows.append({"strategy": name, "timing": timing[name],
                 **suite_outcomes(m, suites, slices)})
  results = {
      "provenance": provenance(), "preset": cfg.name,
      "handover": config_lib.to_dict(hc), "setting": vars(setting),
      "hold_tol": cfg.control.hold_tol, "max_tension": cfg.control.max_tension,
      "n_steps": cfg.control.n_steps, "success_tol": cfg.control.success_tol,
      "success_hold_steps": cfg.control.success_hold_steps,
      "suites": {n: {"n_tasks": len(s), "n_large": int(s.large.sum()), "digest": s.digest()}
                 for n, s in suites.items()},
      "models": dirs, "rows": rows,
      "definitions": {
          "strategy": f"{label}: the policy drives for the first handover.steps control "
                      f"steps, then {hc.strategy} finishes from where it left the rod; rl: "
                      f"the policy alone; {hc.strategy}: the MPC alone, both over the whole "
                      "episode on the same tasks",
          "success": "final keypoint RMSE to the target below control.success_tol",
          "held_success": "RMSE below control.success_tol at each of the last "
                          "control.success_hold_steps control steps",
          "hold_tol": "the MPC's hold on the target (m; 0: off); the policy has none",
          "timing": "wall seconds: policy_s and mpc_s, the handover's two parts, each with "
                    "its program's compile (mpc_resumed: the MPC part was read back from an "
                    "earlier call's resume file); the baselines reuse those compiled programs "
                    "(the policy alone when handover.steps is half the episode); "
                    "ms_per_control_step, the MPC alone's median segment over its control "
                    "steps, all episodes at once",
          "setting": "the MPC's setting after the policy (p_mpc's horizon is what is left of "
                     "the episode); the MPC alone runs the strategy's own",
          "episodes": "per suite, each task's own success, held success, final RMSE (mm) "
                      "and peak clamp force (N), in the suite's task order"}}
  write_json(workdir / "handover.json", results)
  for f in ("handover.resume.npz", "mpc.resume.npz"):
    (workdir / f).unlink(missing_ok=True)
  return results
