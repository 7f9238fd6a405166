"""How far the MPC's plans could get from where a Table I run's closed loop stalled.

``extract`` reads the saved closed-loop state of a finished ``experiments.shape_control``
program (its resume file) and keeps, for every failed episode of one setting and suite,
what the MPC had at the end: the keypoint history, the past actions, the end-effector
pose, the warm-started action sequence and the goal. The second form solves the next
control step again from each of those, through the same learned model and a full
horizon of ``control.steps_per_waypoint``, with each solver (optax optimizer and
learning rate) for ``--steps`` gradient steps, and records the RMSE that the plan
predicts after every step (``dlom_jax.control.mpc.plan_errors``), and which workspace
bounds the final plan runs against (``dlom_jax.sim.env.command_bounds``). If more or better
gradient steps bring the plans below the success threshold, the stall was the
optimisation's; if no solver does, it is the model's or the task's. It writes
``DIR/plan_headroom.json`` and ``DIR/plan_headroom.png``. It runs on a CPU in minutes
for a few episodes.

With ``--loop K`` it runs, from the same states, K control steps of the MPC itself
(``control.grad_steps`` gradient steps each, warm-started, the horizon shrinking) with
the learned model standing in for the simulator (``dlom_jax.control.closed_loop.model_loop``),
and writes ``DIR/model_loop.json`` and ``.png``. That is the closed loop without model
error: a solver that stalls there stalls from the optimisation alone. ``starts`` writes
a states file of the tasks' starts instead (the rod at rest, the target as the goal), so
that ``--loop`` can run whole episodes of position-only MPC in the model.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax import cli, config as config_lib
from dlom_jax.config.schema import is_solver
from dlom_jax.control import closed_loop, mpc, tasks as tasks_lib
from dlom_jax.control.benchmark import check_model_rod, default_model_dirs
from dlom_jax.sim.env import COMMAND_BOUNDS, Workspace, command_bounds
from dlom_jax.utils import (atomic_file, display_path, non_finite_rows, provenance, save_figure,
                            write_json)


STATE_KEYS = ("history", "past_actions", "ee_pose", "actions", "goal", "final_rmse_mm",
              "plan_rmse_mm", "task")


RECORD_STEPS = (0, 1, 2, 5, 10, 20, 50, 100, 200, 500)


def load_dynamics(cfg: config_lib.Config, dynamics_dir: str | Path | None = None):
  """(model, params) of the EA-PE-GAT that the MPC of ``cfg``'s Table I run used, with the
  simulator's command limits in its rollouts, as the closed loop plans."""
  from dlom_jax.models import dynamics

  directory = Path(dynamics_dir or default_model_dirs(cfg.name)[1])
  check_model_rod(directory, cfg.sim)
  model, params = dynamics.load_model(directory / "ea_pe_gat")
  return model.for_plant(Workspace.of(cfg.sim), cfg.control.projection_gradient), params


def extract_stalled(resume: str | Path, tasks_path: str | Path, cfg: config_lib.Config,
                    setting: int = 0, suite: str = "paper") -> dict[str, np.ndarray]:
  """The MPC's last state in each failed episode of ``setting`` on ``suite`` whose loop had
  reached the plan's last waypoint (the target: the setting's ``n_waypoints - 1``, saved
  in the file), so that its next solve aims at the target.

  ``resume`` is a finished program's resume file and ``tasks_path`` the task file of
  its run. Returns arrays with a leading episode axis: history (E, H, K, 2),
  past_actions (E, H-1, 3), ee_pose (E, 3), actions (E, T, 3), goal (E, K, 2),
  final_rmse_mm (E,), plan_rmse_mm (E,) and task (E,), the index in the suite.
  """
  from dlom_jax.control import metrics

  suites = tasks_lib.load_suites(tasks_path, cfg)
  if suite not in suites:
    raise ValueError(f"--suite {suite!r}: the task file holds {sorted(suites)}")
  try:
    with np.load(resume) as f:
      z = dict(f)
  except (OSError, ValueError, zipfile.BadZipFile) as e:  # truncated: BadZipFile
    raise ValueError(f"{resume}: not a resume file of the closed loop's Table I program "
                     f"({type(e).__name__}: {e})") from None
  # The carry's leaves are saved by name (strategies.carry_key): read the ones needed.
  names = {"history": "carry/history", "past": "carry/past_actions",
           "pose": "carry/obs.ee_pose", "keypoints": "carry/obs.keypoints",
           "actions": "carry/actions", "way": "carry/waypoint"}
  missing = [key for key in ["done", *names.values(), "out/rmse", "out/predicted",
                             "hyper/n_waypoints"] if key not in z]
  if missing:
    raise ValueError(f"{resume}: no {missing[0]} in it; not a resume file of this closed "
                     "loop's Table I program (or one from before its carry and settings "
                     "were saved by name)")
  if int(z["done"]) < cfg.control.n_steps:
    raise ValueError(f"{resume}: the program ran {int(z['done'])} of its "
                     f"{cfg.control.n_steps} control steps; extract from a finished one")
  n_settings = z["carry/history"].shape[0]
  if not 0 <= setting < n_settings:
    raise ValueError(f"--setting {setting}: the program ran settings 0..{n_settings - 1}")
  history, past, pose, keypoints, actions, way = (z[names[k]][setting] for k in (
      "history", "past", "pose", "keypoints", "actions", "way"))
  sl = tasks_lib.suite_slices(suites)[suite]
  target = suites[suite].target_keypoints
  rmse = 1e3 * np.asarray(z["out/rmse"][setting, sl, -1], np.float64)
  # The file must be this task file's run: its last shapes are these distances away.
  check = 1e3 * np.asarray(jax.vmap(closed_loop.shape_rmse)(keypoints[sl], target))
  if not np.allclose(check, rmse, atol=1e-2):
    raise ValueError(f"{resume} and {tasks_path}: the saved final shapes are not the recorded "
                     f"distances from these targets (largest gap {np.abs(check - rmse).max():.3g}"
                     " mm); pass the task file of the run")
  plan = metrics.plan_rmse_mm(z["out/predicted"][setting, sl], cfg.sim.n_keypoints)
  last_way = int(np.broadcast_to(z["hyper/n_waypoints"], (n_settings,))[setting]) - 1
  failed = np.nonzero((rmse >= 1e3 * cfg.control.success_tol)
                      & (np.asarray(way[sl]) == last_way))[0]
  pick = lambda x: np.asarray(x[sl][failed])  # noqa: E731
  return {"history": pick(history), "past_actions": pick(past), "ee_pose": pick(pose),
          "actions": pick(actions), "goal": target[failed], "final_rmse_mm": rmse[failed],
          "plan_rmse_mm": plan[failed], "task": failed}


def start_states(tasks_path: str | Path, cfg: config_lib.Config,
                 suite: str = "paper") -> dict[str, np.ndarray]:
  """The MPC's state at the start of every task of ``suite``, in extract_stalled's layout:
  the rod at rest (``closed_loop.episode_init``), no actions yet, the target as the goal.
  ``final_rmse_mm`` holds the start's distance to the target; ``plan_rmse_mm`` is NaN."""
  suites = tasks_lib.load_suites(tasks_path, cfg)
  if suite not in suites:
    raise ValueError(f"--suite {suite!r}: the task file holds {sorted(suites)}")
  s = suites[suite]
  h, e = cfg.dynamics.history, len(s)
  return {"history": np.repeat(s.start_keypoints[:, None], h, axis=1),
          "past_actions": np.zeros((e, h - 1, 3), np.float32),
          "ee_pose": s.start_ee_pose,
          "actions": np.zeros((e, cfg.control.steps_per_waypoint, 3), np.float32),
          "goal": s.target_keypoints, "final_rmse_mm": 1e3 * s.initial_rmse.astype(np.float64),
          "plan_rmse_mm": np.full(e, np.nan), "task": np.arange(e)}  # no plan yet


def save_states(path: str | Path, states: dict, meta: dict) -> None:
  with atomic_file(path, "wb") as f:
    np.savez(f, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **states)


def load_states(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
  try:
    with np.load(path) as z:
      meta = json.loads(bytes(z["meta"]).decode())
      states = {k: z[k] for k in STATE_KEYS}
  except (OSError, KeyError, ValueError, zipfile.BadZipFile) as e:  # truncated: BadZipFile
    raise ValueError(f"{path}: not a states file written by `plan_headroom extract` ({e})") from e
  return states, meta


def parse_solvers(text: str) -> list[tuple[str, float]]:
  """``"sgd:0.1,adam:0.01"`` -> [("sgd", 0.1), ("adam", 0.01)]."""
  out = []
  for item in text.split(","):
    if not is_solver(item):
      raise ValueError(f"--solvers: {item!r}; write optimizer:learning_rate with an optimizer "
                       f"of {sorted(mpc.OPTIMIZERS)} and a finite learning rate > 0")
    name, _, lr = item.partition(":")
    out.append((name, float(lr)))
  return out


def headroom(cfg: config_lib.Config, states: dict, solvers: list[tuple[str, float]],
             n_steps: int, dynamics_dir: str | Path | None = None) -> tuple[dict, dict]:
  """Per solver: the plans' predicted RMSE (mm) after each gradient step, per episode
  (E, n_steps + 1); and, per bound of :data:`~dlom_jax.sim.env.COMMAND_BOUNDS`, the
  fraction of the final plan's steps at which it acts, per episode (E,)."""
  ws = Workspace.of(cfg.sim)

  def plan(model, params, horizon, name, lr):  # (E, n_steps + 1) m², (E, 5)
    def one(h, p, e, u, g):
      errors, actions = mpc.plan_solve(model, params, h, p, e, u, g, jnp.asarray(horizon), lr,
                                       n_steps, jnp.asarray(cfg.sim.u_max), name)
      return errors, command_bounds(ws, e, actions[:horizon]).mean(axis=0)
    return one
  out = _per_solver(cfg, states, solvers, dynamics_dir, plan)
  curves = {key: _rmse_mm(errors, cfg) for key, (errors, _) in out.items()}
  bounds = {key: dict(zip(COMMAND_BOUNDS, np.asarray(active).T)) for key, (_, active)
            in out.items()}
  return curves, bounds


def model_loops(cfg: config_lib.Config, states: dict, solvers: list[tuple[str, float]],
                n_control: int, dynamics_dir: str | Path | None = None) -> dict:
  """Per solver: the RMSE (mm) after each of ``n_control`` control steps of the MPC with
  the learned model as the plant (``closed_loop.model_loop``), at ``control.grad_steps``, per
  episode."""
  def loop(model, params, horizon, name, lr):  # (E, n_control) m²
    # u_max concrete: the model plant's limits are static, so not made inside the trace.
    return lambda h, p, e, u, g: closed_loop.model_loop(
        model, params, h, p, e, u, g, horizon, lr, cfg.control.grad_steps, u_max, n_control,
        name)
  u_max = np.asarray(cfg.sim.u_max, np.float32)
  return {key: _rmse_mm(errors, cfg)
          for key, errors in _per_solver(cfg, states, solvers, dynamics_dir, loop).items()}


def _rmse_mm(errors, cfg: config_lib.Config) -> np.ndarray:
  """Shape errors (m², summed over the keypoints) as RMSE (mm)."""
  return 1e3 * np.sqrt(np.asarray(errors) / cfg.sim.n_keypoints)


def _per_solver(cfg: config_lib.Config, states: dict, solvers: list[tuple[str, float]],
                dynamics_dir, make) -> dict:
  """{"name:lr": what ``make(model, params, horizon, name, lr)``, a function of one
  episode's (history, past actions, ee pose, actions, goal), computes}, vmapped over the
  states' episodes."""
  horizon, buffer = cfg.control.steps_per_waypoint, states["actions"].shape[-2]
  if horizon > buffer:  # the plan would be cut to the buffer and recorded as the horizon
    raise ValueError(f"control.steps_per_waypoint={horizon}: the states' plans hold {buffer} "
                     f"steps; pass a horizon of at most {buffer}, or states saved with a "
                     "longer one")
  model, params = load_dynamics(cfg, dynamics_dir)
  args = [jnp.asarray(states[key]) for key in ("history", "past_actions", "ee_pose", "actions",
                                               "goal")]
  return {f"{name}:{lr:g}": jax.tree_util.tree_map(
      np.asarray, jax.jit(jax.vmap(make(model, params, horizon, name, lr)))(*args))
      for name, lr in solvers}


def summarise(curves: dict[str, np.ndarray], states: dict, cfg: config_lib.Config,
              what: str = "plan_rmse_mm", from_starts: bool = False) -> dict:
  """Medians and counts below the success threshold at a few steps of each (E, S) curve, and
  per episode its best and its last value; ``what`` names the curves' quantity in the keys.
  ``from_starts``: the states are task starts, where no closed loop ran, so their RMSE is the
  start distance and there is no plan."""
  tol = 1e3 * cfg.control.success_tol
  rows = {}
  for key, rmse in curves.items():
    bad = non_finite_rows(rmse)
    if bad.size:  # a diverged rollout, not a failure to count, nor NaN in the JSON
      raise ValueError(f"{key}: {what} is not finite in episodes {bad.tolist()} (tasks "
                       f"{np.asarray(states['task'])[bad].tolist()}); the learned model's "
                       "rollout diverged")
    steps = sorted({s for s in RECORD_STEPS if s < rmse.shape[1]} | {rmse.shape[1] - 1})
    rows[key] = {
        f"median_{what}": {str(s): float(np.median(rmse[:, s])) for s in steps},
        "episodes_below_success_tol": {str(s): int((rmse[:, s] < tol).sum()) for s in steps},
        f"best_{what}": np.min(rmse, axis=1).round(2).tolist(),
        f"last_{what}": rmse[:, -1].round(2).tolist()}
  measured = ({"start_rmse_mm": states["final_rmse_mm"].round(2).tolist()} if from_starts else
              {"closed_loop_final_rmse_mm": states["final_rmse_mm"].round(2).tolist(),
               "closed_loop_plan_rmse_mm": states["plan_rmse_mm"].round(2).tolist()})
  return {"episodes": len(states["task"]), "tasks": states["task"].tolist(), **measured,
          "horizon": cfg.control.steps_per_waypoint, "success_tol_mm": tol, "solvers": rows}


def plot(curves: dict[str, np.ndarray], tol_mm: float, path: Path,
         xlabel: str = "gradient steps from the stalled plan",
         ylabel: str = "plan's predicted RMSE (mm)", title: str = "Plan headroom",
         xscale: str = "symlog") -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(figsize=(5.5, 3.5))
  for key, rmse in curves.items():
    steps = np.arange(rmse.shape[1])
    ax.plot(steps, np.median(rmse, axis=0), label=key)
    ax.fill_between(steps, *np.percentile(rmse, [25, 75], axis=0), alpha=0.2)
  ax.axhline(tol_mm, color="k", ls=":", lw=0.8)
  if xscale == "symlog":
    ax.set_xscale("symlog", linthresh=1)
  ax.set(xlim=(0, rmse.shape[1] - 1), yscale="log", xlabel=xlabel, ylabel=ylabel,
         title=f"{title} (median, quartiles)")
  ax.legend(fontsize=7)
  fig.tight_layout()
  save_figure(fig, path)


def write_start_states(cfg: config_lib.Config, tasks_path, states_path,
                       suite: str = "paper") -> dict:
  """:func:`start_states` of a task file, saved as a states file; returns the states."""
  states = start_states(tasks_path, cfg, suite)
  meta = {"provenance": provenance(), "tasks": display_path(tasks_path), "suite": suite,
          "from": "task starts"}
  save_states(states_path, states, meta)
  return states


def write_stalled_states(cfg: config_lib.Config, resume, tasks_path, states_path,
                         setting: int = 0, suite: str = "paper") -> dict:
  """:func:`extract_stalled` of a finished run, saved as a states file; returns the states."""
  states = extract_stalled(resume, tasks_path, cfg, setting, suite)
  meta = {"provenance": provenance(), "resume": display_path(resume),
          "tasks": display_path(tasks_path), "setting": setting, "suite": suite}
  save_states(states_path, states, meta)
  return states


def write_headroom(cfg: config_lib.Config, states_path, workdir, solvers: list[tuple[str, float]],
                   n_steps: int, dynamics_dir=None) -> dict:
  """:func:`headroom` from a states file; writes ``plan_headroom.json`` and ``.png``."""
  if n_steps < 1:
    raise ValueError(f"n_steps={n_steps}: need at least one gradient step")
  states, meta = load_states(states_path)
  workdir = Path(workdir)
  cli.write_config(cfg, workdir)
  curves, bounds = headroom(cfg, states, solvers, n_steps, dynamics_dir)
  result = {"provenance": provenance(), "preset": cfg.name, "states": display_path(states_path),
            "states_meta": meta,
            **summarise(curves, states, cfg, from_starts=meta.get("from") == "task starts")}
  result["bounds_note"] = ("solvers' bounds_active_fraction: per bound, per episode, the "
                           "fraction of the final plan's steps (its horizon) at which the "
                           "workspace projection applies it (dlom_jax.sim.env.command_bounds)")
  for key, active in bounds.items():
    result["solvers"][key]["bounds_active_fraction"] = {
        name: frac.round(3).tolist() for name, frac in active.items()}
  write_json(workdir / "plan_headroom.json", result)
  plot(curves, 1e3 * cfg.control.success_tol, workdir / "plan_headroom.png")
  return result


def write_model_loop(cfg: config_lib.Config, states_path, workdir,
                     solvers: list[tuple[str, float]], n_control: int,
                     dynamics_dir=None) -> dict:
  """:func:`model_loops` from a states file; writes ``model_loop.json`` and ``.png``."""
  if n_control < 1:
    raise ValueError(f"n_control={n_control}: need at least one control step")
  states, meta = load_states(states_path)
  workdir = Path(workdir)
  cli.write_config(cfg, workdir)
  curves = model_loops(cfg, states, solvers, n_control, dynamics_dir)
  # Column s of a curve is the state after control step s + 1; prepend the start.
  start = states["final_rmse_mm"][:, None]
  curves = {key: np.concatenate([start, c], axis=1) for key, c in curves.items()}
  from_starts = meta.get("from") == "task starts"
  origin = ("the task's start" if from_starts
            else "the measured RMSE where the closed loop stalled")
  result = {"provenance": provenance(), "preset": cfg.name,
            "states": display_path(states_path), "states_meta": meta,
            "control_steps": n_control, "grad_steps": cfg.control.grad_steps,
            "horizon_note": "the horizon starts at its full length at the first control step",
            "note": f"rmse columns: {origin}, then the model plant's RMSE after each "
                    "control step", **summarise(curves, states, cfg, "rmse_mm", from_starts)}
  for key, c in curves.items():
    result["solvers"][key]["median_rmse_mm_every_step"] = np.median(c, axis=0).round(2).tolist()
  write_json(workdir / "model_loop.json", result)
  plot(curves, 1e3 * cfg.control.success_tol, workdir / "model_loop.png",
       xlabel="control steps, the learned model as the plant", ylabel="RMSE to the goal (mm)",
       title=f"Model-plant MPC loop, N = {cfg.control.grad_steps}", xscale="linear")
  return result
