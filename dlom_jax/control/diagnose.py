"""What stops a force-space (Hybrid) episode: the plan, the model or the waypoints.

:func:`hybrid_failures` reads a finished ``shape_control.json`` and, for every failed large
task of each Hybrid setting, sets three measures beside each other:

* **the MPC's own plans** (``plan_rmse_mm``, the learned model's predicted final shape
  against the waypoint in use over the episode's last tenth). When the plans themselves
  predict the failure (plan RMSE at least half the measured RMSE), the optimiser found no
  action sequence that reaches the waypoint through the learned dynamics: ``plan``. When
  they promise success that the simulator does not deliver: ``model``.
* **the waypoints** (:func:`waypoint_errors`): the planner's interior waypoints, before any
  repair, against the exact equilibrium at the same wrench (0 for the exact planner), and
  how many of them the exact map finds infeasible (outside the workspace, the end turned
  past its limit, self-crossing, unstable).
* **the position-only reference**: whether ``p_mpc_short`` with the same solver solved the
  same task. Where it did, force-space planning is what lost the task.

``python -m experiments.diagnose_hybrid`` is its command line.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax import config as config_lib
from dlom_jax.control import tasks as tasks_lib
from dlom_jax.control.planner import force_waypoints
from dlom_jax.control.strategies import RepresentationPair
from dlom_jax.sim import statics

DEFINITIONS = {
    "cause": "plan: the MPC's own plans predicted the failure (plan_rmse_mm >= "
             "PLAN_SHARE x final_rmse_mm), so the optimiser found no actions that reach the "
             "waypoint in the learned model; model: the plans predicted a smaller error than "
             "the simulator gave",
    "waypoint_error_mm": "mean over the planner's interior waypoints and keypoints of the "
                         "distance between its F2PT shape and the exact equilibrium shape "
                         "at the same wrench (before the planner's repair)",
    "infeasible_waypoints": "interior waypoints whose wrench the exact map finds infeasible "
                            "(dlom_jax.sim.statics.check_wrench)",
    "outside_trained_range": "whether the learned P2FT's input (the target) or F2PT's "
                             "(the waypoint wrenches) lies outside the range it was trained "
                             "on, by more than a tenth of it: inside the closed loop's jit "
                             "the models extrapolate there unchecked",
    "reference_success": "whether the position-only reference setting (same solver) "
                         "succeeded on the task",
    "infeasible_path_tasks": "the suite's tasks (large and small) whose force path holds an "
                             "interior wrench the exact map finds infeasible: those that a "
                             "setting with a fallback gives up (planner.path_infeasible)",
    "path_fallback": "for a setting with a fallback: the task gave its force-space path up "
                     "and ran position-only MPC (shape_control.json's path_fallback), so its "
                     "waypoints played no part; fell_back: how many failed tasks did",
}
PLAN_SHARE = 0.5


def waypoint_errors(sim: config_lib.SimConfig, maps: RepresentationPair,
                    suite: tasks_lib.TaskSuite, n_waypoints: int) -> dict[str, np.ndarray]:
  """The planner's interior waypoints on each task of ``suite`` (B tasks).

  Returns ``error_mm`` (B,), the mean distance between the planner's waypoint shapes and
  the exact equilibria at the same wrenches; ``infeasible`` (B,), how many of the
  ``n_waypoints - 1`` interior wrenches fail the exact map's check; and
  ``outside_range`` (B,), whether the learned P2FT's target or the F2PT's waypoint
  wrenches lie outside the range the models were trained on (always False for the exact
  map). The maps run under ``jit`` as in the closed loop, where a learned map's range
  check cannot fire: the rows it would refuse are counted instead.
  """
  if n_waypoints < 2:
    raise ValueError(f"n_waypoints={n_waypoints}: a plan with interior waypoints needs >= 2")
  k = sim.n_keypoints
  targets = jnp.asarray(suite.target_keypoints).reshape(len(suite), -1)
  target_wrench = jax.jit(maps.p2ft.predict)(maps.p2ft_params, targets)
  forces = jax.vmap(lambda w, t: force_waypoints(w, t, n_waypoints))(
      jnp.asarray(suite.start_wrench), target_wrench)[:, :-1]  # (B, W-1, 3): the target is not
  shapes = jax.jit(maps.f2pt.predict)(maps.f2pt_params, forces).reshape(forces.shape[:2] + (k, 2))
  exact = statics.keypoints_from_wrench(sim, forces)
  error = 1e3 * jnp.mean(jnp.linalg.norm(shapes - exact, axis=-1), axis=(-2, -1))
  infeasible = jnp.sum(~statics.check_wrench(sim, forces).feasible, axis=-1)
  outside = np.zeros(len(suite), bool)
  if hasattr(maps.p2ft, "outside_range"):  # learned maps; the exact one has no range
    outside = (maps.p2ft.outside_range(targets)
               | maps.f2pt.outside_range(forces).reshape(len(suite), -1).any(axis=-1))
  return {"error_mm": np.asarray(error), "infeasible": np.asarray(infeasible),
          "outside_range": outside}


def _reference_label(settings: dict, label: str, reference: str) -> str | None:
  mine = settings[label]
  for other, s in settings.items():
    if (other.split("@")[0] == reference and s["optimizer"] == mine["optimizer"]
        and s["learning_rate"] == mine["learning_rate"]):
      return other
  return None


def hybrid_failures(results: dict, suites: dict[str, tasks_lib.TaskSuite],
                    sim: config_lib.SimConfig, planners: dict[str, RepresentationPair],
                    reference: str = "p_mpc_short") -> dict:
  """The failed large tasks of every Hybrid setting of ``results`` (a ``shape_control.json``
  dict), each with its cause, its waypoints' errors and the reference's outcome.

  ``suites``: the task suites the results ran (``tasks.load_suites``); ``planners``: the
  maps of each planner name the settings use (``moving``, ``static``, ``exact``); a
  setting whose planner is missing is refused.
  """
  settings = results["settings"]
  hybrids = [label for label, s in settings.items() if s["n_waypoints"] > 1]
  if not hybrids:
    raise ValueError("the results hold no force-space setting (n_waypoints > 1)")
  missing = sorted({settings[h]["planner"] for h in hybrids} - set(planners))
  if missing:
    raise ValueError(f"settings use the planners {missing}: pass their maps")
  out = {"definitions": DEFINITIONS, "plan_share": PLAN_SHARE, "suites": {}}
  for name, entry in results["suites"].items():
    if name not in suites:
      raise ValueError(f"results ran the {name} suite, which the task file lacks")
    suite = suites[name]
    if len(suite) != entry["n_tasks"]:
      raise ValueError(f"the {name} suite has {len(suite)} tasks, the results {entry['n_tasks']}")
    # The same count of other tasks would be diagnosed against the wrong targets.
    if entry.get("digest") is not None and entry["digest"] != suite.digest():
      raise ValueError(f"the task file's {name} suite is not the one the results ran (digest "
                       f"{suite.digest()}, the results' {entry['digest']}): pass the task file "
                       "of the run")
    rows, waypoints = {}, {}
    for label in hybrids:
      if label not in entry["strategies"]:
        continue
      s = settings[label]
      key = (s["planner"], s["n_waypoints"])
      if key not in waypoints:
        waypoints[key] = waypoint_errors(sim, planners[s["planner"]], suite, s["n_waypoints"])
      way = waypoints[key]
      ref = _reference_label(settings, label, reference)
      ref_tasks = entry["strategies"][ref]["tasks"] if ref in entry["strategies"] else None
      failed = []
      for b, task in enumerate(entry["strategies"][label]["tasks"]):
        if not task["large"] or task["success"]:
          continue
        plan = task.get("plan_rmse_mm")
        cause = (None if plan is None else
                 "plan" if plan >= PLAN_SHARE * task["final_rmse_mm"] else "model")
        failed.append({"task": b, "final_rmse_mm": task["final_rmse_mm"], "plan_rmse_mm": plan,
                       "cause": cause, "waypoint_error_mm": float(way["error_mm"][b]),
                       "infeasible_waypoints": int(way["infeasible"][b]),
                       "outside_trained_range": bool(way["outside_range"][b]),
                       "reference_success": (None if ref_tasks is None
                                             else bool(ref_tasks[b]["success"])),
                       **({"path_fallback": task["path_fallback"]}
                          if "path_fallback" in task else {})})
      large = suite.large
      rows[label] = {
          "planner": s["planner"], "reference": ref, "large_tasks": int(large.sum()),
          "failed_large": len(failed),
          "cause_plan": sum(f["cause"] == "plan" for f in failed),
          "cause_model": sum(f["cause"] == "model" for f in failed),
          "with_infeasible_waypoint": sum(f["infeasible_waypoints"] > 0 for f in failed),
          "outside_trained_range": sum(f["outside_trained_range"] for f in failed),
          "outside_trained_range_large": int(way["outside_range"][large].sum()),
          "reference_solved": sum(bool(f["reference_success"]) for f in failed),
          "waypoint_error_mm_median_failed": (float(np.median([f["waypoint_error_mm"]
                                                                for f in failed]))
                                              if failed else None),
          "waypoint_error_mm_median_large": float(np.median(way["error_mm"][large])),
          # Every task's, failed or not: those a fallback setting gives up.
          "infeasible_path_tasks": np.flatnonzero(way["infeasible"] > 0).tolist(),
          **({"fell_back": sum(f["path_fallback"] for f in failed)}
             if s.get("fallback_horizon") else {}),
          "tasks": failed}
    out["suites"][name] = rows
  return out


def model_dirs(results: dict, transformers: Any = None, static: Any = None,
               default_transformers: Any = None) -> tuple[Any, Any]:
  """(moving-data, static) P2FT/F2PT directories for diagnosing ``results``: those named,
  else those the results record (``results["models"]``, the models the run planned with),
  else ``default_transformers`` for the moving pair and none for the static one."""
  recorded = results.get("models") or {}
  return (transformers or recorded.get("transformers") or default_transformers,
          static or recorded.get("static_transformers"))


def load_planners(sim: config_lib.SimConfig, transformers_dir: Any = None,
                  static_dir: Any = None) -> dict[str, RepresentationPair]:
  """The planners' maps: ``exact`` always, ``moving`` and ``static`` from their directories."""
  from dlom_jax.control.benchmark import load_pair

  out = {"exact": RepresentationPair(statics.ExactRepresentation("exact_p2ft", sim), None,
                                     statics.ExactRepresentation("exact_f2pt", sim), None)}
  if transformers_dir is not None:
    out["moving"] = load_pair(transformers_dir, sim=sim)
  if static_dir is not None:
    out["static"] = load_pair(static_dir, "equilibria", sim=sim)
  return out
