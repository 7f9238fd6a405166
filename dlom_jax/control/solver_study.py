"""MPC solvers at several step budgets, compared at equal compute.

Each grid point of ``control.study.grid`` (``"optimizer:value@budget"``: a solver of
:data:`dlom_jax.control.mpc.OPTIMIZERS`, its learning rate, starting damping or sampling
noise, and its iterations per control step) runs every strategy of
``control.study.strategies`` on every task of ``control.study.suites`` in the MJX
simulator. Its success is set against what it costs: the median wall time of one MPC
solve (the controller's work per control step) for one task and for the study's batch,
and the batched closed loop's time per control step.

One compiled episode program serves every point: the solver choice and the budget are
traced scalars shared by all settings of a call (``stack_settings(...,
shared_solver=True)``), so under ``vmap`` the solver's ``lax.switch`` stays a branch and
the budget bounds a ``while`` loop: a point pays only for its own solver and steps. The
latency likewise comes from one compiled solve per batch size.

:func:`solver_study` writes ``mpc_solvers.json`` (``runs``: one entry per point and
strategy) and ``mpc_solvers.png``; each finished point is kept in
``points/<point>.json`` and a cut-off point resumes from its last segment, so a run
stopped by a time limit continues where it stopped. ``python -m experiments.mpc_solvers``
is its command line.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax import cli, config as config_lib
from dlom_jax.control import metrics, tasks as tasks_lib
from dlom_jax.control.benchmark import (episodes_fingerprint, load_study_inputs,
                                        planner_leaves, solve_inputs)
from dlom_jax.control.mpc import SOLVER_REVISIONS, solve_actions
from dlom_jax.control.strategies import (Models, Setting, episodes_program, run_episodes,
                                         strategy_setting)
from dlom_jax.sim import DLOEnv
from dlom_jax.sim.env import Workspace
from dlom_jax.utils import (call_times_ms, display_path, provenance, save_figure,
                            user_xla_flags, write_json)


@dataclasses.dataclass(frozen=True)
class GridPoint:
  """One solver at one budget: ``optimizer`` of mpc.OPTIMIZERS, its ``value`` (learning
  rate, LM's starting damping, MPPI's noise over u_max) and ``budget`` iterations per
  control step."""

  optimizer: str
  value: float
  budget: int

  @property
  def solver(self) -> str:
    return f"{self.optimizer}:{self.value:g}"

  @property
  def label(self) -> str:
    return f"{self.solver}@{self.budget}"


def parse_point(text: str) -> GridPoint:
  """``"adam:0.01@2"`` -> GridPoint("adam", 0.01, 2)."""
  solver, at, budget = text.partition("@")
  name, colon, value = solver.partition(":")
  try:
    if not (at and colon):
      raise ValueError
    return GridPoint(name, float(value), int(budget))
  except ValueError:
    raise ValueError(f"grid point {text!r}: write optimizer:value@budget, e.g. adam:0.01@2"
                     ) from None


def point_settings(cc: config_lib.ControlConfig, point: GridPoint) -> list[Setting]:
  """The study's strategies under ``point``'s solver, value and budget, labelled by
  strategy."""
  cc = dataclasses.replace(cc, grad_steps=point.budget, optimizer=point.optimizer,
                           learning_rate=point.value)
  return [dataclasses.replace(strategy_setting(name, cc), label=name)
          for name in cc.study.strategies]


def grid_points(grid: tuple[str, ...]) -> list[GridPoint]:
  """The grid's points, refusing two that are one point written twice (``adam:0.01@2``
  and ``adam:1e-2@2``) or that share a label."""
  points = [parse_point(p) for p in grid]
  for i, p in enumerate(points):
    for q, text in zip(points[:i], grid):
      if p == q or p.label == q.label:
        raise ValueError(f"grid point {grid[i]!r} is {text!r} again (label {p.label!r})")
  return points


def solve_latency(models: Models, cfg: config_lib.Config, suite: tasks_lib.TaskSuite,
                  points: list[GridPoint], batch: int, horizon: int,
                  buffer: int | None = None) -> dict[str, float]:
  """Median ms of one MPC solve for ``batch`` tasks at each point (label -> ms), from one
  compiled solve whose solver and budget are traced arguments.

  ``buffer``: the plan buffer's length (default ``horizon``); the rollout runs over all of
  it whatever the horizon, so a buffer longer than the horizon shows what the fixed
  buffer of the closed loop costs a shrinking horizon. One task's solve keeps the
  rollout's activations (``remat=False``, the faster form when they fit); a batch
  recomputes them as the episodes do (``control.remat``).
  """
  buffer = horizon if buffer is None else buffer
  cc = cfg.control
  optimizers = tuple(dict.fromkeys(p.optimizer for p in points))
  max_steps = max(p.budget for p in points)
  remat = cc.remat if batch > 1 else False
  model = dataclasses.replace(
      models.dynamics.for_plant(Workspace.of(cfg.sim), cc.projection_gradient), unroll=cc.unroll)
  history, past, pose, targets = solve_inputs(suite, batch, model.history)
  actions = jnp.zeros((batch, buffer, 3))
  u_max = jnp.asarray(cfg.sim.u_max)

  def solve(hist, pa, po, tgt, act, value, steps, index):
    return solve_actions(model, models.dynamics_params, hist, pa, po, act, tgt,
                         jnp.asarray(horizon), value, steps, u_max, max_steps, optimizers,
                         remat=remat, optimizer_index=index)[0]

  fn = jax.jit(jax.vmap(solve, in_axes=(0, 0, 0, 0, 0, None, None, None)))
  out = {}
  for p in points:
    args = (history, past, pose, targets, actions, jnp.float32(p.value), jnp.int32(p.budget),
            jnp.int32(optimizers.index(p.optimizer)))
    out[p.label] = statistics.median(call_times_ms(fn, *args, calls=cc.study.latency_calls,
                                                   budget_s=30.0, min_calls=3))
  return out


def measure_latency(models: Models, cfg: config_lib.Config, suite: tasks_lib.TaskSuite,
                    points: list[GridPoint], n_episodes: int, horizon: int, workdir: Path,
                    log=print) -> dict:
  """:func:`solve_latency` at ``control.study.latency_batch_sizes`` and at the study's
  batch (``n_episodes``), and for one task at each of ``control.study.latency_horizons``
  in the full buffer and in one cut to it, kept in ``workdir/latency.json``
  (``b<batch>`` or ``b1_h<horizon>_buffer<length>`` -> point -> ms, the ``device`` and
  the ``provenance`` of the call that measured last). What that file holds for this
  device and these points is read back, not measured again; a file from another device,
  or for another model, horizon, solver tuple, rollout form, tasks or XLA flags
  (``inputs``), is measured again, since timings compare only on one device and setup."""
  path = workdir / "latency.json"
  device = device_name()
  inputs = _latency_inputs(models, cfg, suite, points, horizon)
  latency = _read_json(path) if path.exists() else {}
  if latency.get("device") != device or latency.get("inputs") != inputs:
    latency = {"device": device, "inputs": inputs}

  def save():  # with the provenance of the call that measured last
    latency["provenance"] = provenance()
    write_json(path, latency)

  # Batch 1 always: it is the study's x-axis (ms_per_control_step_one_task).
  for b in sorted(set(cfg.control.study.latency_batch_sizes) | {1, n_episodes}):
    key = f"b{b}"
    if key not in latency or set(latency[key]) != {p.label for p in points}:
      t0 = time.perf_counter()
      latency[key] = solve_latency(models, cfg, suite, points, b, horizon)
      log(f"solve latency at batch {b} ({time.perf_counter() - t0:.0f} s, compile included): "
          + ", ".join(f"{k} {v:.1f} ms" for k, v in latency[key].items()))
      save()
  for h in cfg.control.study.latency_horizons:
    # A shrinking horizon's solve with the closed loop's full buffer, and with a buffer
    # cut to the horizon: what a compute that followed the horizon would save.
    for key, buffer in ((f"b1_h{h}_buffer{horizon}", horizon), (f"b1_h{h}_buffer{h}", h)):
      if key not in latency or set(latency[key]) != {p.label for p in points}:
        latency[key] = solve_latency(models, cfg, suite, points, 1, h, buffer)
        log(f"solve latency, one task, horizon {h} in a buffer of {buffer}: "
            + ", ".join(f"{k} {v:.1f} ms" for k, v in latency[key].items()))
        save()
  return latency


def _latency_inputs(models: Models, cfg: config_lib.Config, suite: tasks_lib.TaskSuite,
                    points: list[GridPoint], horizon: int) -> str:
  """A digest of what the latency depends on besides the device and the points."""
  h = hashlib.sha256(json.dumps([horizon, cfg.control.remat, cfg.control.unroll,
                                 [p.optimizer for p in points],
                                 user_xla_flags()]).encode())
  for leaf in jax.tree_util.tree_leaves(models.dynamics_params):
    h.update(np.asarray(leaf).tobytes())
  for f in ("start_keypoints", "start_ee_pose", "target_keypoints"):
    h.update(np.ascontiguousarray(getattr(suite, f)).tobytes())
  return h.hexdigest()


def point_fingerprint(settings: list[Setting], suite: tasks_lib.TaskSuite,
                      cfg: config_lib.Config, models: Models, program) -> str:
  """What a point's saved episodes and summaries must match: the episodes' fingerprint,
  the program's solver tuple and step bound (the carried solver state's layout), the
  planners' parameters, the success definitions its summaries used and its solvers'
  revisions (:data:`dlom_jax.control.mpc.SOLVER_REVISIONS`)."""
  # The planners join after the fields below, as before they joined the episodes'
  # fingerprint, so that the points saved in results/ still match.
  h = hashlib.sha256(episodes_fingerprint(settings, suite, cfg, models,
                                          with_planners=False).encode())
  h.update(json.dumps([list(program.optimizers), program.max_grad_steps,
                       cfg.control.success_tol, cfg.control.success_hold_steps,
                       cfg.control.abrupt_factor]).encode())
  # A revision joins only past the first, so the points saved before revisions still match.
  revised = sorted({(s.optimizer, SOLVER_REVISIONS[s.optimizer]) for s in settings
                    if SOLVER_REVISIONS[s.optimizer] > 1})
  if revised:
    h.update(json.dumps(revised).encode())
  for leaf in planner_leaves(models):
    h.update(leaf.tobytes())
  return h.hexdigest()


def _read_json(path: Path) -> dict:
  """A file this study wrote, or an error that names it."""
  try:
    return json.loads(path.read_text())
  except (OSError, ValueError) as e:
    raise ValueError(f"{path}: unreadable ({e}); delete it to measure or run that part "
                     "again") from None


def _slug(point: GridPoint) -> str:
  return point.label.replace(":", "_").replace("@", "_b")


def _summaries(out: dict, settings: list[Setting], suites: dict, joined, cfg) -> dict:
  m = metrics.episode_metrics(out["rmse"], out["keypoints"], out["actions"],
                              joined.start_keypoints[None], cfg.sim, cfg.control,
                              out["unstable"], out["predicted"], out.get("wrench"))
  rows = {}
  for s, setting in enumerate(settings):
    rows[setting.label] = {
        name: metrics.summarise({k: v[s, sl] for k, v in m.items()}, suites[name].large)
        for name, sl in tasks_lib.suite_slices(suites).items()}
  return rows


def solver_study(cfg: config_lib.Config, workdir: str | Path, tasks_path: str | Path,
                 transformers_dir=None, dynamics_dir=None, static_dir=None,
                 episodes: bool = True, finished_only: bool = False, log=print) -> dict:
  """Runs the study's grid and writes ``mpc_solvers.json`` and ``mpc_solvers.png`` to
  ``workdir``; returns the results. ``tasks_path``: the committed task file (the suites
  the benchmark ran). The models default to the preset's (``pretrained/`` for the paper
  preset); ``static_dir``: the equilibrium-trained P2FT and F2PT, for ``hybrid_static``.
  ``episodes=False`` measures the latency alone (``latency.json``), e.g. in a process of
  its own with XLA's GEMM autotuning, which the episodes turn off; a later call with
  episodes reads it back if it was measured on the same device. ``finished_only`` runs
  and measures nothing: it writes the two files from the points a stopped run finished
  and its ``latency.json``, on any device, and lists the other points as not run."""
  study = cfg.control.study
  if cfg.control.max_tension_sweep:
    raise ValueError(f"control.max_tension_sweep={cfg.control.max_tension_sweep}: the solver "
                     "study takes one guard, control.max_tension")
  base = point_settings(cfg.control, parse_point(study.grid[0]))
  models, suites, dirs = load_study_inputs(
      cfg, tasks_path, study.suites, study.large_only, any(s.planner == "static" for s in base),
      transformers_dir, dynamics_dir, static_dir)
  return run_study(cfg, workdir, models, suites, dirs, episodes, finished_only, log)


def run_study(cfg: config_lib.Config, workdir: str | Path, models: Models,
              suites: dict[str, tasks_lib.TaskSuite], model_dirs: dict | None = None,
              episodes: bool = True, finished_only: bool = False, log=print) -> dict:
  """:func:`solver_study` on loaded ``models`` and ``suites`` (name -> TaskSuite);
  ``model_dirs`` is recorded as where the models came from."""
  workdir = Path(workdir)
  cc, study = cfg.control, cfg.control.study
  points = grid_points(study.grid)
  env = DLOEnv(cfg.sim)
  base = point_settings(cc, points[0])
  joined = tasks_lib.join_suites(suites)
  n_episodes = len(base) * len(joined)
  horizon = max(s.plan_buffer for s in base)

  if finished_only:
    path = workdir / "latency.json"
    if not path.exists():
      raise FileNotFoundError(f"{path}: no latency measured; --finished-only reports a run "
                              "that measured it (run the study, or --latency-only, first)")
    latency = _read_json(path)
    missing = [p.label for p in points if p.label not in latency.get("b1", {})]
    if missing:
      raise ValueError(f"{path}: no latency for {missing}; it was measured for another grid")
  else:
    cli.write_config(cfg, workdir)
    latency = measure_latency(models, cfg, joined, points, n_episodes, horizon, workdir, log)
  if not episodes:
    return {"latency_ms": latency}
  program = episodes_program(env, models, base, n_steps=cc.n_steps,
                             segment_steps=cc.segment_steps,
                             remat=cc.remat, unroll=cc.unroll,
                             optimizers=tuple(p.optimizer for p in points),
                             max_grad_steps=max(p.budget for p in points),
                             projection_gradient=cc.projection_gradient)
  starts = joined.start_states(env)
  targets = jnp.asarray(joined.target_keypoints)
  (workdir / "points").mkdir(parents=True, exist_ok=True)
  results = []
  for point in points:
    settings = point_settings(cc, point)
    fingerprint = point_fingerprint(settings, joined, cfg, models, program)
    done = workdir / "points" / f"{_slug(point)}.json"
    saved = _read_json(done) if done.exists() else {}
    # A skipped point is judged again: the limit or the device may have changed.
    if saved.get("fingerprint") == fingerprint and not saved.get("skipped"):
      results.append(saved)
      log(f"{point.label}: finished earlier ({display_path(done)})")
      continue
    if finished_only or (study.run_points and point.label not in study.run_points):
      why = ("not run: the run stopped before this point" if not saved else
             saved["why"] if saved.get("skipped") else
             "not run: its saved episodes are for other inputs")
      results.append({"point": point.label, "fingerprint": fingerprint, "skipped": True,
                      "why": why})
      log(f"{point.label}: {why}")
      continue
    estimate = latency[f"b{n_episodes}"][point.label] * cc.n_steps / 1e3
    if study.max_point_s and estimate > study.max_point_s:
      row = {"point": point.label, "fingerprint": fingerprint, "skipped": True,
             "estimated_episode_s": estimate,
             "why": f"its solves alone would take {estimate:.0f} s for {n_episodes} episodes, "
                    f"over control.study.max_point_s={study.max_point_s:g}"}
      log(f"{point.label}: skipped ({row['why']})")
      write_json(done, row)
      results.append(row)
      continue
    resume = workdir / "points" / f"{_slug(point)}.resume.npz"
    t0 = time.perf_counter()
    out, invocations = run_episodes(program, starts, targets,
                                    program.hyper(settings, shared_solver=True), resume=resume,
                                    fingerprint=fingerprint,
                                    log=lambda msg: log(f"{point.label}: {msg}"))
    steady = [x for inv in invocations for x in inv[1:]]
    row = {"point": point.label, "fingerprint": fingerprint, "skipped": False,
           "optimizer": point.optimizer, "value": point.value, "budget": point.budget,
           "wall_s": time.perf_counter() - t0, "segment_s": invocations,
           "ms_per_control_step_batched": (1e3 * statistics.median(steady) / cc.segment_steps
                                           if steady else None),
           "episodes": n_episodes, "device": device_name(),
           "unstable_episodes": {st.label: int(out["unstable"][i].sum())
                                 for i, st in enumerate(settings)},
           "strategies": _summaries(out, settings, suites, joined, cfg)}
    write_json(done, row)
    resume.unlink(missing_ok=True)
    results.append(row)
    log(f"{point.label}: " + "; ".join(
        f"{name} " + ", ".join(f"{suite} large {r['large']['success_rate']:.1%}"
                               for suite, r in rows.items() if "large" in r)
        for name, rows in row["strategies"].items()))

  out = {"provenance": provenance(), "preset": cfg.name, "finished_only": finished_only,
         "study": config_lib.to_dict(study), "n_steps": cc.n_steps,
         "success_tol": cc.success_tol, "success_hold_steps": cc.success_hold_steps,
         "max_tension": cc.max_tension, "hold_tol": cc.hold_tol,
         "suites": {n: {"n_tasks": len(s), "n_large": int(s.large.sum()), "digest": s.digest()}
                    for n, s in suites.items()},
         "models": model_dirs,
         "latency_ms": latency, "control_period_ms": 1e3 * cfg.sim.control_dt,
         # Programs this call compiled for its points' segments: 1, one served them all
         # (0 when every point was read back from an earlier call).
         "compiled_segment_programs": program.segment.cache_size(),
         "definitions": DEFINITIONS}
  out["runs"], out["skipped"] = runs_table(results, latency, n_episodes)
  write_json(workdir / "mpc_solvers.json", out)
  plot_study(out, workdir / "mpc_solvers.png")
  return out


def device_name() -> str:
  """The kind of the device this process runs on, e.g. 'NVIDIA H100 80GB HBM3'."""
  return jax.devices()[0].device_kind


DEFINITIONS = {
    "budget": "solver iterations per control step (gradient steps, Levenberg-Marquardt "
              "steps or MPPI iterations of mpc.MPPI_SAMPLES samples each)",
    "ms_per_control_step_one_task": "median wall time of one MPC solve for one task (the "
                                    "controller's work per control step), rollout "
                                    "activations kept (no remat)",
    "ms_per_solve_batched": "the same for all the study's episodes at once, rematerialised "
                            "as in the episodes",
    "ms_per_control_step_batched": "the batched closed loop (simulator included): median "
                                   "segment time over its control steps, all episodes at once",
    "success_rate": "final keypoint RMSE below success_tol; held_success_rate: below it at "
                    "each of the last success_hold_steps control steps",
    "max_tension": "every point's tension guard (N; 0: off), control.max_tension",
    "hold_tol": "every point's hold on the target (m; 0: off), control.hold_tol",
}


def runs_table(results: list[dict], latency: dict, n_episodes: int) -> tuple[list, list]:
  """(runs, skipped). runs: one entry per point run and strategy: solver, strategy, budget,
  latencies and each suite's summaries (``<suite>.large.success_rate`` and so on);
  skipped: one per point skipped or not run, with its latencies and its reason."""
  runs, skipped = [], []
  for row in results:
    point = parse_point(row["point"])
    common = {"solver": point.solver, "optimizer": point.optimizer, "budget": point.budget,
              "ms_per_control_step_one_task": latency.get("b1", {}).get(point.label),
              "ms_per_solve_batched": latency.get(f"b{n_episodes}", {}).get(point.label),
              "device": row.get("device"), "latency_device": latency.get("device")}
    if row.get("skipped"):
      skipped.append({**common, "why": row["why"]})
      continue
    for strategy, suites in row["strategies"].items():
      runs.append({**common, "strategy": strategy,
                   "ms_per_control_step_batched": row["ms_per_control_step_batched"],
                   "unstable_episodes": row["unstable_episodes"][strategy], **suites})
  return runs, skipped


def plot_study(results: dict, path: Path) -> None:
  """Success on each suite's large tasks against one task's solve latency: one curve per
  solver and strategy (held success dotted, with crosses)."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  runs = results["runs"]
  suites = [s for s in results["suites"] if any(s in r and "large" in r[s] for r in runs)]
  fig, axes = plt.subplots(1, max(1, len(suites)), figsize=(5.2 * max(1, len(suites)), 4.0),
                           squeeze=False)
  curves = sorted({(r["strategy"], r["solver"]) for r in runs})
  colours = dict(zip(sorted({c[1] for c in curves}), plt.cm.tab10.colors))
  styles = dict(zip(sorted({c[0] for c in curves}), ("o-", "s--", "^-.", "d:")))
  for ax, suite in zip(axes[0], suites):
    for strategy, solver in curves:
      pts = sorted((r["ms_per_control_step_one_task"], r[suite]["large"]["success_rate"],
                    r[suite]["large"].get("held_success_rate"))
                   for r in runs if (r["strategy"], r["solver"]) == (strategy, solver)
                   and r["ms_per_control_step_one_task"] is not None)
      if not pts:
        continue
      x, y, held = zip(*pts)
      ax.plot(x, 100 * np.asarray(y), styles[strategy], color=colours[solver],
              label=f"{strategy}, {solver}")
      if all(h is not None for h in held):
        ax.plot(x, 100 * np.asarray(held), ":x", color=colours[solver], lw=0.8, ms=4)
    ax.axvline(results["control_period_ms"], color="k", lw=0.6, ls=":")
    ax.set(xscale="log", xlabel="one task's MPC solve per control step (ms)",
           ylabel="large-task success (%)",
           title=f"{suite} suite ({results['suites'][suite]['n_large']} large)",
           ylim=(0, 102))
  axes[0][0].legend(fontsize=7)
  fig.tight_layout()
  save_figure(fig, path)
