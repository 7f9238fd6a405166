"""Shape-control metrics and their statistics (host-side NumPy).

* **success**: the final keypoint RMSE to the target is below ``control.success_tol``
  (0.01 m, the paper's threshold).
* **held success** (ours): the RMSE is below the threshold at every one of the last
  ``control.success_hold_steps`` control steps. An MPC with the paper's terminal cost
  meets its goal at the ends of its horizons and can drift between them, so a success
  read at one step can depend on where that step falls in the horizon.
* **final RMSE** (mm) and **RMSE over time**.
* **steps to success**: for a successful episode, the first control step after which
  the RMSE is below the threshold (NaN for an episode that fails, even one that passed
  through the band on its way).
* **abrupt shape change** (the paper's Fig. 11): in one control step some keypoint
  moves more than ``control.abrupt_factor`` times the most that a rigid motion of the
  whole rod by the applied end-effector command could move it,
  ``dt * (|u_xy| + |u_theta| * L)``, plus 1 mm. A rod that follows the gripper
  quasi-statically stays within a small multiple of that; a snap-through between
  equilibria exceeds it many times over.

Success rates get Wilson 95% intervals, mean RMSEs percentile-bootstrap 95% intervals. An
episode in which the simulator became unstable (a NaN, or the weld to the gripper tore)
is a failure, counted apart, and its RMSE is left out of the means.
"""

from __future__ import annotations

import math

import numpy as np

from dlom_jax.config import ControlConfig, SimConfig


def episode_metrics(rmse: np.ndarray, keypoints: np.ndarray, actions: np.ndarray,
                    start_keypoints: np.ndarray, sim: SimConfig, cc: ControlConfig,
                    unstable: np.ndarray | None = None,
                    predicted: np.ndarray | None = None,
                    wrench: np.ndarray | None = None) -> dict:
  """Per-episode metrics for arrays with any leading axes (...).

  rmse (..., T) m, keypoints (..., T, K, 2), actions (..., T, 3) as applied,
  start_keypoints (..., K, 2) (broadcastable), unstable (...) the simulator's flag,
  predicted (..., T) the MPC's own final shape error (m², summed over keypoints) for
  its optimised plan, if it has one, and wrench (..., T, 3) the true clamp wrench, whose
  largest force |[Fx, Fy]| over the episode is ``peak_clamp_force_n`` (N; what the tension
  guard bounds). An unstable episode counts as a failure; its final RMSE and peak force
  are NaN (left out of means). Returns arrays of shape (...).
  """
  rmse = np.asarray(rmse, np.float64)
  bad = np.zeros(rmse.shape[:-1], bool) if unstable is None else np.asarray(unstable, bool)
  rmse = np.where(bad[..., None], np.nan, rmse)
  below = rmse < cc.success_tol
  first = np.argmax(below, axis=-1).astype(np.float64) + 1
  start = np.broadcast_to(np.expand_dims(start_keypoints, -3), keypoints[..., :1, :, :].shape)
  prev = np.concatenate([start, keypoints[..., :-1, :, :]], axis=-3)
  moved = np.max(np.linalg.norm(keypoints - prev, axis=-1), axis=-1)  # (..., T)
  u = np.asarray(actions, np.float64)
  bound = sim.control_dt * (np.linalg.norm(u[..., :2], axis=-1) + np.abs(u[..., 2]) * sim.length)
  ratio = moved / (bound + 1e-3)
  with np.errstate(invalid="ignore"):
    success = (rmse[..., -1] < cc.success_tol) & ~bad
    held = below[..., -cc.success_hold_steps:].all(axis=-1) & ~bad
  steps = np.where(success, first, np.nan)
  out = {"success": success, "held_success": held, "final_rmse_mm": 1e3 * rmse[..., -1],
         "steps_to_success": steps, "abrupt_steps": np.where(bad, 0, (ratio > cc.abrupt_factor)
                                                            .sum(axis=-1)),
         "max_move_ratio": np.where(bad, np.nan, ratio.max(axis=-1)), "unstable": bad}
  if predicted is not None:
    out["plan_rmse_mm"] = np.where(bad, np.nan, plan_rmse_mm(predicted, keypoints.shape[-2]))
  if wrench is not None:
    force = np.linalg.norm(np.asarray(wrench, np.float64)[..., :2], axis=-1).max(axis=-1)
    out["peak_clamp_force_n"] = np.where(bad, np.nan, force)
  return out


def plan_rmse_mm(predicted: np.ndarray, n_keypoints: int) -> np.ndarray:
  """The RMSE (mm) that the MPC's optimised plans predict for themselves over an episode's
  last tenth: the learned model's final shape against the waypoint in use (the target
  once on the last one). predicted (..., T) in m², summed over keypoints -> (...).

  Beside the measured final RMSE it tells the two ways an episode can stall: a plan
  that does not reach the goal even in the model (both high, the optimiser's fault)
  from a model that is wrong (predicted low, measured high).
  """
  predicted = np.asarray(predicted, np.float64)
  tail = max(1, predicted.shape[-1] // 10)
  return 1e3 * np.sqrt(np.mean(predicted[..., -tail:], axis=-1) / n_keypoints)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
  """95% Wilson score interval of a binomial proportion."""
  if n == 0:
    return (math.nan, math.nan)
  p = successes / n
  denom = 1 + z * z / n
  centre = (p + z * z / (2 * n)) / denom
  half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
  return (max(0.0, centre - half), min(1.0, centre + half))


def bootstrap_mean_ci(values: np.ndarray, n_boot: int = 2000, seed: int = 0
                      ) -> tuple[float, float]:
  """Percentile-bootstrap 95% interval of the mean (deterministic)."""
  values = np.asarray(values, np.float64)
  if values.size == 0:
    return (math.nan, math.nan)
  rng = np.random.default_rng(seed)
  means = values[rng.integers(0, values.size, (n_boot, values.size))].mean(axis=1)
  return (float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5)))


def summarise(m: dict, large: np.ndarray) -> dict:
  """Statistics of one strategy over a suite: per class (large, small) and overall."""
  large = np.asarray(large, bool)
  out = {}
  for name, sel in (("large", large), ("small", ~large), ("all", np.ones_like(large))):
    n = int(sel.sum())
    if n == 0:
      continue
    k = int(m["success"][sel].sum())
    rmse = m["final_rmse_mm"][sel]
    rmse = rmse[np.isfinite(rmse)]
    steps = m["steps_to_success"][sel]
    reached = steps[np.isfinite(steps)]
    out[name] = {
        "n": n, "success_rate": k / n, "success_ci95": wilson_interval(k, n),
        "final_rmse_mm_mean": float(rmse.mean()) if rmse.size else None,
        "final_rmse_mm_ci95": bootstrap_mean_ci(rmse),
        "final_rmse_mm_median": float(np.median(rmse)) if rmse.size else None,
        "unstable_episodes": int(m["unstable"][sel].sum()) if "unstable" in m else 0,
        "steps_to_success_median": float(np.median(reached)) if reached.size else None,
        "abrupt_episodes": int((m["abrupt_steps"][sel] > 0).sum()),
    }
    if "held_success" in m:
      held = int(m["held_success"][sel].sum())
      out[name]["held_success_rate"] = held / n
      out[name]["held_success_ci95"] = wilson_interval(held, n)
    if "peak_clamp_force_n" in m:
      peak = m["peak_clamp_force_n"][sel]
      peak = peak[np.isfinite(peak)]
      out[name]["peak_clamp_force_n_median"] = float(np.median(peak)) if peak.size else None
      out[name]["peak_clamp_force_n_max"] = float(peak.max()) if peak.size else None
    failed = sel & ~m["success"] & np.isfinite(m["final_rmse_mm"])
    if "plan_rmse_mm" in m and failed.any():
      out[name]["failed_episodes"] = int(failed.sum())
      out[name]["failed_final_rmse_mm_median"] = float(np.median(m["final_rmse_mm"][failed]))
      out[name]["failed_plan_rmse_mm_median"] = float(np.median(m["plan_rmse_mm"][failed]))
  return out
