"""The shape-control benchmark: Hybrid against position-only MPC (the paper's Table I).

:func:`shape_control` draws (or loads) the task suites (:mod:`dlom_jax.control.tasks`),
loads the planner's P2FT and F2PT and the dynamics model, and runs every strategy of
``control.strategies`` on every task of ``control.suites`` (both by default) in the MJX
simulator, as one jitted program per MPC horizon (:func:`run_by_horizon`). It writes
``shape_control.json`` (Table I beside the paper's, the extended suite with 95% intervals,
per-task rows, wall times and the MPC's per-step latency), ``shape_control_errors.png``
(RMSE over time, as Fig. 9), ``shape_control_snapshots.png`` (as Fig. 10) and an
animation ``shape_control_<strategy>.gif`` of the snapshot task for each strategy.
``python -m experiments.shape_control`` is its command line.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import statistics
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax import cli, config as config_lib
from dlom_jax.control import metrics, tasks as tasks_lib
from dlom_jax.control.mpc import optimise_actions
from dlom_jax.control.perturbations import stack_perturbations
from dlom_jax.control.strategies import (OFF_AT_ZERO, Models, RepresentationPair, Setting,
                                         episodes_program, resume_devices, run_episodes,
                                         stack_settings, strategy_settings)
from dlom_jax.control.strategies import check_models as check_model_keypoints
from dlom_jax.models import dynamics, representation
from dlom_jax.train.trainer import CheckpointError
from dlom_jax.sim import DLOEnv
from dlom_jax.sim.env import Workspace
from dlom_jax.utils import (call_times_ms, display_path, provenance, read_json, save_figure,
                            write_json)
from dlom_jax.viz import animate_episode

# The repository's committed models (pretrained/), the paper preset's defaults.
PRETRAINED = Path(__file__).resolve().parents[2] / "pretrained"
# The paper's Table I: success rates on its 8 large and 2 small tasks, and the RMSE.
PAPER_TABLE = {
    "hybrid": {"large": 1.0, "small": 1.0, "rmse_mm": 8.44},
    "p_mpc": {"large": 0.125, "small": 1.0, "rmse_mm": 189.0},
    "rl": {"large": 0.25, "small": 1.0, "rmse_mm": 94.6},
}


DEFINITIONS = {
    "success": "final keypoint RMSE to the target below control.success_tol (0.01 m)",
    "held_success": "RMSE below control.success_tol at each of the last "
                    "control.success_hold_steps control steps (ours; see dlom_jax.control.metrics)",
    "max_tension": "the closed loop's tension guard (N; 0: off): above it the clamp's force "
                   "stops the command's translation away from the clamp "
                   "(dlom_jax.control.closed_loop.tension_guard); every setting's, but a "
                   "setting labelled @max_tension=N (control.max_tension_sweep) runs under N, "
                   "as its entry under settings says",
    "hold_tol": "the closed loop's hold on the target (m; 0: off): while the measured "
                "shape error to the target is below it the command is zero; each setting's "
                "own, under settings",
    "projection_gradient": "the derivative the MPC's model rollout takes through the "
                           "workspace projection of its commands: exact (zero for what it "
                           "clips) or straight_through (that of the unprojected pose); the "
                           "predictions are the same (control.projection_gradient)",
    "rmse_mm": "the paper's Table I RMSE, read as the mean over the suite's tasks of the final "
               "keypoint RMSE, in mm",
    "steps_to_success": "for a successful episode, the first control step after which the "
                        "RMSE is below the success threshold; medians over the successful "
                        "episodes (a failed one that passed through the band counts not)",
    "abrupt_episodes": "episodes with a step in which a keypoint moved more than "
                       "control.abrupt_factor times dt*(|u_xy| + |u_theta|*L) + 1 mm "
                       "(see dlom_jax.control.metrics)",
    "large/small": "keypoint RMSE from start to target >= tasks.large_min_rmse, or within "
                   "[tasks.small_min_rmse, tasks.small_max_rmse] (see dlom_jax.control.tasks)",
    "travel_steps": "control steps the gripper needs to move straight from the start pose to "
                    "the target's at u_max (a lower bound for any strategy); every task has at "
                    "most tasks.max_travel_steps",
    "ci95": "Wilson score interval for success rates, percentile bootstrap for mean RMSE",
    "rmse_mm_curve": "per task: the RMSE (mm) after every curve_every(control.n_steps)-th "
                     "control step (every 10th of 200), ending with the last",
    "plan_rmse_mm": "the RMSE that the MPC's optimised plans predict for themselves (the "
                    "learned model's final shape against the waypoint in use) over the "
                    "episode's last tenth; failed_*_median: medians over the failed episodes, "
                    "where a plan RMSE near the measured one means the plans themselves fall "
                    "short (dlom_jax.control.metrics.plan_rmse_mm)",
    "path_fallback": "per task, for a setting with a fallback (hybrid_static_fallback): the "
                     "exact map found an interior wrench of its force-space path infeasible, "
                     "and the episode ran position-only MPC over fallback_horizon steps "
                     "instead; path_fallbacks: how many tasks of the suite did",
    "mpc_step_ms": "median wall time of one jitted, vmapped MPC solve (grad_steps gradient "
                   "steps through a rollout of the horizon) for the given number of tasks "
                   "(key suffix _b<tasks>); _no_remat: without rematerialising the rollout "
                   "in the backward pass; _unroll<k>: the rollout's lax.scan unrolled k steps",
}


def curve_every(n_steps: int) -> int:
  """The per-task RMSE curves keep every this-many control steps (10 of 200), the last
  step always among them."""
  every = max(1, n_steps // 20)
  while n_steps % every:
    every -= 1
  return every


def default_model_dirs(preset: str) -> tuple[Path, Path]:
  if preset == "paper":
    return PRETRAINED / "transformers", PRETRAINED / "dynamics"
  return Path(f"runs/{preset}/transformers"), Path(f"runs/{preset}/dynamics")


# What makes another rod for a learned model: its geometry, material, damping, keypoints
# and control step. The physics step, solver, settling and workspace limits are the
# plant's, which the simulator and DynamicsModel.for_plant apply at run time.
MODEL_ROD_FIELDS = ("n_capsules", "length", "diameter", "young_modulus", "joint_damping",
                    "armature", "density", "n_keypoints", "control_dt")


def check_model_rod(directory: str | Path, sim: config_lib.SimConfig) -> None:
  """Refuses the models under ``directory`` if its training run's ``config.json`` names
  another rod than ``sim`` in a field of MODEL_ROD_FIELDS (the first one named): their
  maps and predictions would be another rod's, unwarned. A directory without the file
  (models placed by hand) has no rod to compare."""
  file = Path(directory) / "config.json"
  if not file.exists():
    return
  saved = read_json(file, lambda r: isinstance(r, dict) and isinstance(r.get("sim"), dict),
                    "a training run's config (with a sim section)")
  try:  # one from before a sim field was added holds its default
    diffs = config_lib.section_differences(saved["sim"], sim, "sim", MODEL_ROD_FIELDS)
  except config_lib.ConfigError as e:
    raise CheckpointError(f"{file}: its sim section is not a rod of this version ({e})"
                          ) from None
  if diffs:
    raise CheckpointError(f"{directory}: models trained on another rod than this run's "
                          f"(first difference, {file.name} vs ours: {diffs[0]}); pass the "
                          "preset and overrides they were trained with, or models of this rod")


def load_pair(directory: str | Path, trained_on: str = "moving",
              sim: config_lib.SimConfig | None = None) -> RepresentationPair:
  """The P2FT and F2PT under ``directory`` (``p2ft/`` and ``f2pt/``), refusing a directory
  of another model, one trained on other data than ``trained_on`` (``moving``: the
  random-destination trajectories; ``equilibria``: static states) and, with ``sim``, one
  trained on another rod (check_model_rod)."""
  directory = Path(directory)
  if sim is not None:
    check_model_rod(directory, sim)
  out = []
  for name in ("p2ft", "f2pt"):
    model, params = representation.load_model(directory / name)
    if not model.name.endswith(name):
      raise CheckpointError(f"{directory / name}: holds a {model.name} model, not a {name}")
    if model.trained_on != trained_on:
      raise CheckpointError(f"{directory / name}: a {name} trained on {model.trained_on} data; "
                            f"this planner needs one trained on {trained_on} data")
    out += [model, params]
  return RepresentationPair(*out)


def load_models(transformers_dir: str | Path, dynamics_dir: str | Path,
                dynamics_name: str = "ea_pe_gat", static_dir: str | Path | None = None,
                sim: config_lib.SimConfig | None = None) -> Models:
  """The planner's P2FT and F2PT, a dynamics model and, with ``static_dir``, the
  equilibrium-trained P2FT and F2PT, each from its own checkpoint directory; with ``sim``,
  each directory trained on another rod is refused (check_model_rod)."""
  moving = load_pair(transformers_dir, sim=sim)
  if sim is not None:
    check_model_rod(dynamics_dir, sim)
  dyn, d_params = dynamics.load_model(Path(dynamics_dir) / dynamics_name)
  static = None if static_dir is None else load_pair(static_dir, "equilibria", sim=sim)
  return Models(dyn, d_params, moving.p2ft, moving.p2ft_params, moving.f2pt,
                moving.f2pt_params, static=static)


def check_models(models: Models, cfg: config_lib.Config) -> None:
  """Refuses models whose keypoint count is not the preset's (see strategies.check_models)."""
  check_model_keypoints(models, cfg.sim.n_keypoints)


def run_settings(env: DLOEnv, models: Models, settings: list[Setting],
                 suite: tasks_lib.TaskSuite, cfg: config_lib.Config,
                 resume: Path | None = None, devices: list | None = None) -> tuple[dict, dict]:
  """Runs every setting on every task of ``suite`` in one program; returns (out, timing).

  The episodes advance ``control.segment_steps`` control steps per call of one compiled
  segment; with ``resume`` the run saves its state after each segment and picks up
  from there when started again (a run may be cut short by a time limit), and a run
  that finished is read back rather than run again; the caller deletes the file once the
  results are written. The tasks are sharded over ``devices`` (default: all local
  devices) when their count divides by it. ``control.perturb``, when any of it is on,
  perturbs every setting's episodes alike.
  """
  cc = cfg.control
  devices = jax.local_devices() if devices is None else list(devices)
  program = episodes_program(env, models, settings, n_steps=cc.n_steps,
                             segment_steps=cc.segment_steps,
                             remat=cc.remat, unroll=cc.unroll,
                             projection_gradient=cc.projection_gradient)
  starts = suite.start_states(env)
  targets = jnp.asarray(suite.target_keypoints)
  hyper = stack_settings(settings)
  perturb = (stack_perturbations([cc.perturb] * len(settings), cfg.sim.n_keypoints)
             if cc.perturb.active else None)
  fingerprint = episodes_fingerprint(settings, suite, cfg, models)
  resumed = resume is not None and resume.exists()
  t0 = time.perf_counter()
  out, invocations = run_episodes(program, starts, targets, hyper, resume=resume,
                                  fingerprint=fingerprint,
                                  log=lambda msg: print(msg, flush=True), devices=devices,
                                  perturb=perturb)
  t1 = time.perf_counter()
  if out["unstable"].any():  # failures of that episode, not of the benchmark
    bad = [(settings[s].label, int(b)) for s, b in np.argwhere(out["unstable"])]
    print(f"warning: the simulator became unstable in {len(bad)} episode(s) (setting, task): "
          f"{bad[:10]}; they count as failures", flush=True)
  steady = [x for inv in invocations for x in inv[1:]]
  timing = {"wall_s": t1 - t0, "episodes": len(settings) * len(suite),
            "devices": [str(d) for d in devices],
            # Where each invocation of segment_s ran: a run resumed elsewhere has several.
            "segment_devices": (resume_devices(resume) if resume is not None and resume.exists()
                                else None),
            "control_steps": cc.n_steps, "segment_steps": program.segment_steps,
            "segment_s": invocations, "resumed": resumed,
            "ms_per_control_step": (1e3 * statistics.median(steady) / program.segment_steps
                                    if steady else None),
            "note": "wall_s: this invocation, compile included; segment_s: the segments' wall "
                    "times, one list per invocation that ran any (each list's first includes "
                    "its compile); ms_per_control_step: median of the other segments, all "
                    "episodes at once"}
  return out, timing


def resume_file(stem: Path, horizon: int) -> Path:
  """Where :func:`run_by_horizon` keeps the state of the program for one horizon."""
  return stem.with_name(f"{stem.name}_h{horizon}.resume.npz")


def run_by_horizon(env: DLOEnv, models: Models, settings: list[Setting],
                   suite: tasks_lib.TaskSuite, cfg: config_lib.Config,
                   resume_stem: Path | None = None, one_program: bool = False
                   ) -> tuple[dict, dict]:
  """:func:`run_settings` once per plan buffer (``Setting.plan_buffer``, the longest
  horizon), merged in the order of
  ``settings``; returns (out, timing). ``one_program``: once, over the longest horizon
  (``control.one_program``).

  One program rolls every setting's model out over the longest horizon among them, so
  the 50-step Hybrid batched with the 200-step P-MPC would pay for 200 steps; a program
  per horizon costs one more compile instead. Each group resumes from its own file,
  ``<resume_stem>_h<horizon>.resume.npz`` (:func:`resume_file`), which also keeps a
  finished group's outputs while the next runs, so a rerun after a cut-off skips it.
  Waypoint arrays are padded to the most waypoints with the last one (the target).
  """
  groups: dict[int, list[int]] = {}
  for i, setting in enumerate(settings):
    groups.setdefault(setting.plan_buffer, []).append(i)
  if one_program:
    groups = {max(groups): list(range(len(settings)))}
  outs, run_order, timing = [], [], {"wall_s": 0.0, "episodes": 0, "programs": {}}
  for h, idx in sorted(groups.items()):
    run_order += idx
    resume = None if resume_stem is None else resume_file(resume_stem, h)
    out, t = run_settings(env, models, [settings[i] for i in idx], suite, cfg, resume)
    outs.append(out)
    timing["programs"][f"h{h}"] = {"settings": [settings[i].label for i in idx], **t}
    timing["wall_s"] += t["wall_s"]
    timing["episodes"] += t["episodes"]
  n_way = max(o["waypoints"].shape[2] for o in outs)
  for o in outs:
    pad = n_way - o["waypoints"].shape[2]
    if pad:
      o["waypoints"] = np.concatenate([o["waypoints"]] + [o["waypoints"][:, :, -1:]] * pad, 2)
  order = np.argsort(run_order)  # from the run order back to the settings' order
  merged = {k: np.concatenate([o[k] for o in outs], axis=0)[order] for k in outs[0]}
  return merged, timing


def planner_leaves(models: Models) -> list:
  """The planners' parameters (the moving P2FT/F2PT, and the static pair if loaded) as
  arrays: what a fingerprint of episodes that plan must cover."""
  planners = [models.p2ft_params, models.f2pt_params]
  if models.static is not None:
    planners += [models.static.p2ft_params, models.static.f2pt_params]
  return [np.asarray(leaf) for leaf in jax.tree_util.tree_leaves(planners)]


def episodes_fingerprint(settings: list[Setting], suite: tasks_lib.TaskSuite,
                         cfg: config_lib.Config, models: Models,
                         with_planners: bool = True) -> str:
  """What a resume file of these episodes must match: the settings, the simulator, the
  loop's options, the tasks, the dynamics model's parameters and (``with_planners``) the
  planners' (:func:`planner_leaves`): a resumed run plans its waypoints again."""
  h = hashlib.sha256()
  h.update(json.dumps([_setting_fields(vars(s)) for s in settings], sort_keys=True).encode())
  # Only what the episodes depend on: a rerun with other benchmark settings still resumes.
  cc = cfg.control
  h.update(config_lib.to_json(cfg.sim).encode())
  # The guard joins only when on, so files from before it still resume.
  h.update(json.dumps([cc.n_steps, cc.segment_steps]
                      + ([cc.max_tension] if cc.max_tension else [])
                      + ([] if cc.remat and cc.unroll == 1 else [cc.remat, cc.unroll])
                      + ([] if cc.projection_gradient == "exact"
                         else [cc.projection_gradient])).encode())
  if cc.perturb.active:  # likewise
    h.update(config_lib.to_json(cc.perturb).encode())
  for f in tasks_lib.ARRAYS:
    h.update(np.ascontiguousarray(getattr(suite, f)).tobytes())
  for leaf in jax.tree_util.tree_leaves(models.dynamics_params):
    h.update(np.asarray(leaf).tobytes())
  for leaf in planner_leaves(models) if with_planners else []:
    h.update(leaf.tobytes())
  return h.hexdigest()


# What the readers of results files say a file is not, beside the tests that decide it.
SHAPE_CONTROL_KIND = "a shape_control.json: it holds no 'settings', 'suites' and 'table'"
PPO_RESULTS_KIND = "a ppo.json: it lacks 'training', 'suites' or a table with an 'rl' row"


def is_shape_control(results: object) -> bool:
  """Whether a loaded JSON is a benchmark's ``shape_control.json``."""
  return isinstance(results, dict) and {"settings", "suites", "table"} <= set(results)


def is_ppo_results(results: object) -> bool:
  """Whether a loaded JSON is a PPO run's ``ppo.json`` (the RL row and its training)."""
  return (isinstance(results, dict) and isinstance(results.get("table"), dict)
          and "rl" in results["table"] and "suites" in results and "training" in results)


def merge_rl_row(table: dict, ppo_results: dict) -> dict:
  """Puts the RL row and per-suite summaries of ``ppo.json`` into a ``shape_control.json``
  dict, in place (whichever of the two experiments finishes last writes the full table)."""
  table["table"]["rl"] = {**ppo_results["table"]["rl"], "source": "ppo.json"}
  table.setdefault("suites", {})
  for name, entry in ppo_results["suites"].items():
    table["suites"].setdefault(name, {"strategies": {}})["strategies"]["rl"] = entry
  return table


def path_fallbacks(waypoint: np.ndarray, setting: Setting) -> np.ndarray:
  """(B,) whether each episode gave up its force-space path for position-only MPC, from its
  per-step ``waypoint`` (B, T): such an episode is on the target from its first step
  (:func:`dlom_jax.control.strategies.fall_back`), which a path of several waypoints is not."""
  return (np.asarray(waypoint)[:, 0] == setting.n_waypoints - 1) & (setting.n_waypoints > 1)


def _setting_fields(setting: dict) -> dict:
  """A setting's fields as its fingerprint and merge key read them: its guard, its hold and
  its fallback only when on, so that resume files and results from before the fields still
  match their twins."""
  return {k: v for k, v in setting.items() if k not in OFF_AT_ZERO or v}


def _setting_key(label: str, setting: dict) -> str:
  # The strategy's name joins the hyperparameters: p_mpc and p_mpc_short share them when
  # the horizons agree, and are still two rows.
  return json.dumps([label.split("@")[0],
                    {k: v for k, v in _setting_fields(setting).items() if k != "label"}],
                    sort_keys=True)


def _rename_latency(key: str, rename: dict[str, str]) -> str:
  """A ``mpc_step_ms`` key (``<label>_h<horizon>_b<tasks>...``) under its merged label."""
  for label in sorted(rename, key=len, reverse=True):
    if key.startswith(f"{label}_h"):
      return rename[label] + key[len(label):]
  return key


# What a results file (shape_control.json, robustness.json) from before a field ran with.
ABSENT_DEFAULTS = {"hold_tol": 0.0, "projection_gradient": "exact"}
# What a merged table takes from its first part (the others must agree where it matters).
EPISODE_FIELDS = ("n_steps", "success_tol")
MERGED_FIELDS = ("preset", "definitions", "success_hold_steps", "max_tension", "models",
                 "control_period_ms")


def merge_results(parts: list[dict], rl: dict | None = None) -> dict:
  """One ``shape_control.json`` from runs of the same tasks with other strategies or suites.

  A long benchmark may have to run its programs in separate calls (a time limit, or one
  machine per horizon, or the paper suite for every solver and the extended suite for the
  one chosen on it): each part keeps its own provenance and timing under ``parts``, and the
  strategies, suites and table are their union, in the parts' order. A setting is matched
  by its hyperparameters, not its label: ``hybrid`` run with Adam alone in one part and
  ``hybrid@adam:0.01`` in another are one row, and a label that another part gives to other
  hyperparameters is renamed ``<strategy>@<optimizer>:<learning rate>``. Refuses parts of
  other tasks (suite sizes, and each suite's ``digest`` where both parts have one), presets,
  success definitions, tension guards, holds or projection gradients, and a setting that
  ran one suite twice.
  ``rl`` (a ``ppo.json``) adds the RL row.
  """
  if not parts:
    raise ValueError("nothing to merge")
  first = parts[0]
  for p in parts[1:]:
    for key in ("preset", "success_hold_steps", "max_tension", "hold_tol", "perturb",
                "projection_gradient"):
      a, b = first.get(key, ABSENT_DEFAULTS.get(key)), p.get(key, ABSENT_DEFAULTS.get(key))
      if a != b:
        raise ValueError(f"parts differ in {key}: {a!r} and {b!r}")
    # The episode length and the success threshold, recorded since they were compared: a
    # part from before is taken as it comes.
    for key in EPISODE_FIELDS:
      if key in first and key in p and first[key] != p[key]:
        raise ValueError(f"parts differ in {key}: {first[key]!r} and {p[key]!r}")
  for i, p in enumerate(parts):
    missing = [k for k in MERGED_FIELDS + ("settings", "suites", "table", "provenance")
               if k not in p]
    if missing:
      raise ValueError(f"part {i} has no {missing}: not a shape_control.json, or one written "
                       "before these fields were recorded (run it again to merge it)")
  sizes: dict[str, tuple] = {}
  for p in parts:
    for suite, entry in p["suites"].items():
      size = (entry["n_tasks"], entry.get("n_large"))
      if sizes.setdefault(suite, size) != size:
        raise ValueError(f"parts ran different {suite} suites")
  digests = tasks_lib.same_tasks([p["suites"] for p in parts])
  labels: dict[str, str] = {}  # a setting's hyperparameters -> its merged label
  settings: dict[str, dict] = {}
  renames = []
  for p in parts:
    rename = {}
    for label, setting in p["settings"].items():
      key = _setting_key(label, setting)
      if key not in labels:
        new = label
        if new in settings:  # the same name for other hyperparameters
          new = (f"{label.split('@')[0]}@{setting['optimizer']}:"
                 f"{float(setting['learning_rate']):g}")
          if new in settings:
            raise ValueError(f"setting {label!r}: its label {new!r} is taken by another "
                             "setting; merge its parts separately")
        labels[key] = new
        settings[new] = {**setting, "label": new}
      rename[label] = labels[key]
    renames.append(rename)
  merged = {k: first[k] for k in MERGED_FIELDS}
  for key, default in ABSENT_DEFAULTS.items():
    merged[key] = first.get(key, default)
  if "perturb" in first:
    merged["perturb"] = first["perturb"]
  merged.update({k: first[k] for k in EPISODE_FIELDS if all(k in p for p in parts)})
  # The merge's own commit (the code that joined the parts); each part keeps its device.
  merged["provenance"] = {"merged": True,
                          **{k: provenance()[k] for k in ("command", "commit", "date")},
                          "parts": [p["provenance"] for p in parts]}
  merged["solvers"] = sorted({s for p in parts for s in p.get("solvers", [])})
  merged["settings"] = settings
  merged["timing"] = {"parts": [p["timing"] for p in parts]}
  merged["mpc_step_ms"] = {}
  for p, rename in zip(parts, renames):
    for key, ms in p.get("mpc_step_ms", {}).items():
      new = _rename_latency(key, rename)
      if merged["mpc_step_ms"].setdefault(new, ms) != ms:
        raise ValueError(f"latency {new!r} was measured in more than one part")
  merged["suites"] = {}
  for suite, (n_tasks, n_large) in sizes.items():
    rows: dict[str, dict] = {}
    for p, rename in zip(parts, renames):
      for label, row in p["suites"].get(suite, {}).get("strategies", {}).items():
        if label == "rl":
          continue
        if rename[label] in rows:
          raise ValueError(f"setting {rename[label]!r} ran the {suite} suite in more than "
                           "one part")
        rows[rename[label]] = row
    merged["suites"][suite] = {"n_tasks": n_tasks, "n_large": n_large, "strategies": rows}
    if digests.get(suite) is not None:
      merged["suites"][suite]["digest"] = digests[suite]
  merged["table"] = {}
  for p, rename in zip(parts, renames):
    for label, row in p["table"].items():
      if label != "rl":
        merged["table"][rename[label]] = row
  merged["table"]["rl"] = {"ours": None, "paper": PAPER_TABLE["rl"], "note": "no ppo.json given"}
  if rl is not None:
    merge_rl_row(merged, rl)
  return merged


def solve_inputs(suite: tasks_lib.TaskSuite, batch: int, history: int) -> tuple:
  """A timed solve's inputs for ``batch`` tasks, the suite's starts and targets in turn:
  (history (B, H, K, 2) of the start shape at rest, past actions (B, H-1, 3) of zeros,
  the start pose (B, 3), the target (B, K, 2))."""
  idx = np.arange(batch) % len(suite.start_keypoints)
  return (jnp.asarray(np.repeat(suite.start_keypoints[idx][:, None], history, axis=1)),
          jnp.zeros((batch, history - 1, 3)), jnp.asarray(suite.start_ee_pose[idx]),
          jnp.asarray(suite.target_keypoints[idx]))


def load_study_inputs(cfg: config_lib.Config, tasks_path: str | Path, suite_names,
                      large_only: bool, needs_static: bool, transformers_dir=None,
                      dynamics_dir=None, static_dir=None) -> tuple[Models, dict, dict]:
  """What a study over the committed suites loads: (models, suites, where the models came
  from). The models default to the preset's; ``needs_static`` refuses a missing
  ``static_dir`` (the ``hybrid_static`` planner's pair). ``suite_names`` of the task file,
  only their large tasks with ``large_only``."""
  t_dir, d_dir = default_model_dirs(cfg.name)
  if static_dir is None and needs_static:
    raise ValueError("hybrid_static needs the equilibrium-trained P2FT and F2PT: pass their "
                     "directory (--static-transformers DIR)")
  models = load_models(transformers_dir or t_dir, dynamics_dir or d_dir, static_dir=static_dir,
                       sim=cfg.sim)
  check_models(models, cfg)
  suites = tasks_lib.select_suites(tasks_lib.load_suites(tasks_path, cfg), suite_names)
  if large_only:
    suites = {n: s.take(np.nonzero(s.large)[0]) for n, s in suites.items()}
  dirs = {"transformers": display_path(transformers_dir or t_dir),
          "dynamics": display_path(dynamics_dir or d_dir),
          "static_transformers": display_path(static_dir) if static_dir else None}
  return models, suites, dirs


def mpc_latency(models: Models, cfg: config_lib.Config, suite: tasks_lib.TaskSuite,
                setting: Setting, batch: int, remat: bool = True, unroll: int = 1) -> float:
  """Median ms of one MPC solve (the controller's work per control step) for ``batch`` tasks,
  with ``setting``'s optimizer, learning rate, gradient steps and horizon, in its plan
  buffer (``Setting.plan_buffer``: a fallback's horizon lengthens it).

  ``remat=False`` keeps the rollout's activations for the backward pass instead of
  recomputing them (affordable for a few tasks; see ``DynamicsModel.rollout``);
  ``unroll`` is the rollout's ``lax.scan`` unroll.
  """
  cc = cfg.control
  horizon = setting.steps_per_waypoint
  model = dataclasses.replace(
      models.dynamics.for_plant(Workspace.of(cfg.sim), cc.projection_gradient), unroll=unroll)
  history, past, pose, targets = solve_inputs(suite, batch, models.dynamics.history)
  u_max = jnp.asarray(cfg.sim.u_max)

  def solve(hist, pa, po, tgt, actions):
    return optimise_actions(model, models.dynamics_params, hist, pa, po, actions, tgt,
                            jnp.asarray(horizon), jnp.asarray(setting.learning_rate),
                            jnp.asarray(setting.grad_steps), u_max, setting.grad_steps,
                            setting.optimizer, remat=remat)[0]

  fn = jax.jit(jax.vmap(solve))
  actions = jnp.zeros((batch, setting.plan_buffer, 3))
  return statistics.median(call_times_ms(fn, history, past, pose, targets, actions,
                                         calls=cc.bench_calls, budget_s=30.0, min_calls=3))


def arc_inputs(env: DLOEnv, n: int = 8) -> SimpleNamespace:
  """Start and target shapes for timing the solve: settled arcs bent one way and the other."""
  bends = np.linspace(0.5, 2.5, n)
  starts = [env.reset(bend=b, forward=False) for b in bends]
  goals = [env.reset(bend=-b, forward=False) for b in bends]
  return SimpleNamespace(start_keypoints=np.stack([np.asarray(x.keypoints) for x in starts]),
                         start_ee_pose=np.stack([np.asarray(x.ee_pose) for x in starts]),
                         target_keypoints=np.stack([np.asarray(x.keypoints) for x in goals]))


def plot_errors(out: dict, labels: list[str], suite: tasks_lib.TaskSuite, cfg, path: Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  large = np.nonzero(suite.large)[0][:3].tolist()
  small = np.nonzero(~suite.large)[0][:1].tolist()
  picks = large + small
  fig, axes = plt.subplots(1, len(picks), figsize=(3.6 * len(picks), 3.0), squeeze=False)
  for ax, b in zip(axes[0], picks):
    for s, label in enumerate(labels):
      ax.plot(np.arange(1, cfg.control.n_steps + 1), 1e3 * out["rmse"][s, b], label=label)
    ax.axhline(1e3 * cfg.control.success_tol, color="k", ls=":", lw=0.8)
    ax.set(title=f"task {b} ({'large' if suite.large[b] else 'small'})", xlabel="control step",
           ylabel="RMSE to target (mm)", yscale="log")
  axes[0][0].legend()
  fig.tight_layout()
  save_figure(fig, path)


def snapshot_task(suite: tasks_lib.TaskSuite) -> int:
  """The task shown in snapshots and animations: the third large one, as in the paper."""
  large = np.nonzero(suite.large)[0]
  return int(large[min(2, len(large) - 1)]) if len(large) else 0


def plot_snapshots(out: dict, labels: list[str], suite: tasks_lib.TaskSuite, cfg,
                   path: Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  b = snapshot_task(suite)
  t_max = cfg.control.n_steps
  times = sorted({0, t_max // 4, t_max // 2, 3 * t_max // 4, t_max - 1})
  fig, axes = plt.subplots(1, len(labels), figsize=(4.2 * len(labels), 4.0), squeeze=False)
  colours = plt.cm.viridis(np.linspace(0, 1, len(times)))
  for ax, (s, label) in zip(axes[0], enumerate(labels)):
    ax.plot(*suite.start_keypoints[b].T, "o-", color="0.6", lw=1, ms=2, label="start")
    for c, t in zip(colours, times):
      ax.plot(*out["keypoints"][s, b, t].T, "o-", color=c, lw=1.2, ms=2, label=f"step {t + 1}")
    n_way = int(cfg.control.n_waypoints) if label.startswith("hybrid") else 1
    for w in out["waypoints"][s, b, :max(n_way - 1, 0)]:
      ax.plot(*w.T, ":", color="tab:orange", lw=1)
    ax.plot(*suite.target_keypoints[b].T, "k--", lw=1.5, label="target")
    ax.set(title=f"{label}, task {b}: final {1e3 * out['rmse'][s, b, -1]:.1f} mm", aspect="equal",
           xlabel="x (m)", ylabel="y (m)")
  axes[0][0].legend(fontsize=7)
  fig.tight_layout()
  save_figure(fig, path)


def shape_control(cfg: config_lib.Config, workdir: str | Path, transformers_dir=None,
                  dynamics_dir=None, tasks_path=None, bench: bool = True,
                  episodes: bool = True, static_dir=None, animate: bool = True) -> dict:
  """Runs the benchmark and writes ``shape_control.json`` and the figures to ``workdir``.

  ``tasks_path`` names a saved task file, which must exist; without it the suites are
  drawn into ``workdir/tasks.npz`` (or read from there). ``static_dir`` holds the
  equilibrium-trained P2FT and F2PT (for ``hybrid_static``). ``bench=False`` keeps an
  earlier call's latency; ``episodes=False`` measures only the latency
  (``shape_control_latency.json``), e.g. to compare XLA flags, and returns it.
  ``animate=False`` draws no animations (matplotlib takes seconds per frame batch).
  """
  if not (bench or episodes):
    raise ValueError("bench=False with episodes=False leaves nothing to run")
  workdir = Path(workdir)
  env = DLOEnv(cfg.sim)
  t_dir, d_dir = default_model_dirs(cfg.name)
  settings = strategy_settings(cfg.control)
  labels = [s.label for s in settings]
  timed = set(cfg.control.bench_strategies) - {label.split("@")[0] for label in labels}
  if bench and timed:  # nothing of theirs would be timed, and the latency file emptied
    raise ValueError(f"control.bench_strategies={cfg.control.bench_strategies}: "
                     f"{sorted(timed)} not among the strategies run, "
                     f"control.strategies={cfg.control.strategies}; time those, or pass "
                     "--no-bench")
  if static_dir is None and any(s.planner == "static" for s in settings):
    raise ValueError("hybrid_static needs the equilibrium-trained P2FT and F2PT: pass their "
                     "directory (--static-transformers DIR)")
  models = load_models(transformers_dir or t_dir, dynamics_dir or d_dir, static_dir=static_dir,
                       sim=cfg.sim)
  check_models(models, cfg)
  if episodes and (workdir / "ppo.json").exists():  # a bad one is refused before, not after
    read_json(workdir / "ppo.json", is_ppo_results, PPO_RESULTS_KIND)
  if episodes:
    suites = tasks_lib.select_suites(
        tasks_lib.named_or_drawn_suites(env, cfg, tasks_path, workdir / "tasks.npz"),
        cfg.control.suites)
    # Both suites in one batch: one compile, and the GPU sees all episodes at once.
    joined = tasks_lib.join_suites(suites)
  elif tasks_path:  # a saved suite needs no simulation at all
    joined = tasks_lib.join_suites(tasks_lib.select_suites(tasks_lib.load_suites(tasks_path, cfg),
                                                           cfg.control.suites))
  else:  # the solve's cost does not depend on the shapes: arcs need no equilibrium search
    joined = arc_inputs(env)
  # Once the inputs are read: a refused run leaves the directory's config as it was.
  cli.write_config(cfg, workdir)
  latency = {}
  if bench:  # first: it needs no simulator, so it is there even if the episodes fail
    for label, setting in zip(labels, settings):
      if (label.split("@")[0] not in cfg.control.bench_strategies
          or setting.max_tension != cfg.control.max_tension):  # the guard's copy: same solve
        continue
      for b in cfg.control.bench_batch_sizes:
        # One task's activations fit; batches need the rematerialised backward pass.
        variants = ([(remat, k) for k in cfg.control.bench_unrolls for remat in (True, False)]
                    if b == 1 else [(True, 1)])
        for remat, unroll in variants:
          key = (f"{label}_h{setting.steps_per_waypoint}_b{b}" + ("" if remat else "_no_remat")
                 + ("" if unroll == 1 else f"_unroll{unroll}"))
          latency[key] = mpc_latency(models, cfg, joined, setting, b, remat, unroll)
          print(f"MPC solve, {key}: {latency[key]:.1f} ms", flush=True)
    write_json(workdir / "shape_control_latency.json",
               {"provenance": provenance(), "mpc_step_ms": latency,
                "grad_steps": cfg.control.grad_steps,
                "xla_flags": os.environ.get("XLA_FLAGS", ""),
                "control_period_ms": 1e3 * cfg.sim.control_dt})
    if not episodes:
      return {"mpc_step_ms": latency}
  elif (workdir / "shape_control_latency.json").exists():  # measured by an earlier call
    latency = read_json(workdir / "shape_control_latency.json",
                        lambda r: isinstance(r, dict) and "mpc_step_ms" in r,
                        "a shape_control_latency.json (no 'mpc_step_ms')")["mpc_step_ms"]
  out, timing = run_by_horizon(env, models, settings, joined, cfg, workdir / "episodes",
                               cfg.control.one_program)
  m = metrics.episode_metrics(out["rmse"], out["keypoints"], out["actions"],
                              joined.start_keypoints[None], cfg.sim, cfg.control, out["unstable"],
                              out["predicted"], out.get("wrench"))
  results = {"provenance": provenance(), "preset": cfg.name, "definitions": DEFINITIONS,
             "solvers": sorted({f"{s.optimizer}:{s.learning_rate:g}" for s in settings}),
             "success_hold_steps": cfg.control.success_hold_steps,
             "n_steps": cfg.control.n_steps, "success_tol": cfg.control.success_tol,
             "max_tension": cfg.control.max_tension, "hold_tol": cfg.control.hold_tol,
             "projection_gradient": cfg.control.projection_gradient,
             **({"perturb": config_lib.to_dict(cfg.control.perturb)}
                if cfg.control.perturb.active else {}),
             "settings": {s.label: vars(s) for s in settings},
             "models": {"transformers": display_path(transformers_dir or t_dir),
                        "dynamics": display_path(dynamics_dir or d_dir),
                        "static_transformers": (display_path(static_dir) if static_dir
                                                else None)},
             "timing": timing, "mpc_step_ms": latency,
             "control_period_ms": 1e3 * cfg.sim.control_dt, "suites": {}, "table": {}}
  for name, sl in tasks_lib.suite_slices(suites).items():
    suite = suites[name]
    n = len(suite)
    entry = {"n_tasks": n, "n_large": int(suite.large.sum()), "digest": suite.digest(),
             "strategies": {}}
    travel = tasks_lib.travel_steps(suite.start_ee_pose, suite.target_ee_pose, cfg.sim)
    every = curve_every(cfg.control.n_steps)
    for s, label in enumerate(labels):
      ms = {k: v[s, sl] for k, v in m.items()}
      fell = (path_fallbacks(out["waypoint"][s, sl], settings[s])
              if settings[s].fallback_horizon else None)
      entry["strategies"][label] = metrics.summarise(ms, suite.large)
      # Per task, for every suite: later analyses need no rerun.
      entry["strategies"][label]["tasks"] = [
          {"large": bool(suite.large[b]), "initial_rmse_mm": 1e3 * float(suite.initial_rmse[b]),
           "travel_steps": int(travel[b]),
           **{k: (None if np.isnan(v[b]) else float(v[b])) if v.dtype.kind == "f"
              else v[b].item() for k, v in ms.items()},
           "rmse_mm_curve": (1e3 * out["rmse"][s, sl][b, every - 1::every]).round(2).tolist(),
           **({"path_fallback": bool(fell[b])} if fell is not None else {})}
          for b in range(n)]
      if fell is not None:
        entry["strategies"][label]["path_fallbacks"] = int(fell.sum())
    results["suites"][name] = entry
  paper = results["suites"].get("paper", {}).get("strategies", {})
  for label in labels:
    if label in paper:
      row = paper[label]
      results["table"][label] = {
          "ours": {"large": row.get("large", {}).get("success_rate"),
                   "small": row.get("small", {}).get("success_rate"),
                   "rmse_mm": row["all"]["final_rmse_mm_mean"]},
          "paper": PAPER_TABLE.get(label.split("@")[0]) if label.split("@")[0] in (
              "hybrid", "p_mpc") else None}
  results["table"]["rl"] = {"ours": None, "paper": PAPER_TABLE["rl"],
                            "note": "no ppo.json here yet: run experiments.train_ppo"}
  if (workdir / "ppo.json").exists():  # PPO evaluated first (or in parallel): its row joins
    merge_rl_row(results, read_json(workdir / "ppo.json", is_ppo_results, PPO_RESULTS_KIND))
  write_json(workdir / "shape_control.json", results)
  paper_idx = np.arange(len(suites["paper"])) if "paper" in suites else np.arange(len(joined))
  part = {k: out[k][:, paper_idx] for k in ("rmse", "keypoints", "waypoints", "waypoint")}
  plot_errors(part, labels, joined.take(paper_idx), cfg, workdir / "shape_control_errors.png")
  paper_suite = joined.take(paper_idx)
  plot_snapshots(part, labels, paper_suite, cfg, workdir / "shape_control_snapshots.png")
  b = snapshot_task(paper_suite)
  for s, label in enumerate(labels if animate else []):
    if "@" in label:  # the first solver's rows are animated; the others are in the figures
      continue
    animate_episode(part["keypoints"][s, b], paper_suite.target_keypoints[b],
                    workdir / f"shape_control_{label}.gif", start=paper_suite.start_keypoints[b],
                    waypoints=part["waypoints"][s, b], waypoint_index=part["waypoint"][s, b],
                    rmse=part["rmse"][s, b], title=f"{label}, task {b}")
  for h in {s.plan_buffer for s in settings}:  # everything is written: not needed
    resume_file(workdir / "episodes", h).unlink(missing_ok=True)
  return results
