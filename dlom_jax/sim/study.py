"""Evidence for the simulator's timestep and integrator, and the rod's settling time.

Runs in C MuJoCo (float64, the same scene MJX runs) on the CPU:
  * timestep study: the end-effector sweeps from the reset arc at constant velocity;
    every (integrator, timestep) pair is compared with a 0.1 ms reference on
    keypoints and wrench at the control instants, and flagged if it blows up;
  * settling: after the sweep the end-effector stops; with the paper's damping the rod
    keeps creeping. Reports when every keypoint is within 1 mm and 0.1 mm of the final
    rest shape and when the keypoint speed falls below ``sim.settle_tol``.
Writes ``sim_study.json``. ``python -m experiments.sim_study`` is its
command line.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from dlom_jax.config import Config, SimConfig
from dlom_jax.sim import reference, scene
from dlom_jax.sim.env import arc_tip_pose
from dlom_jax.utils import provenance, write_json


SWEEPS = {  # constant end-effector velocities (m/s, m/s, rad/s) held for 3 s
    "inward_up_ccw": (-0.04, 0.03, 0.15),
    "inward_down_cw": (-0.05, -0.04, -0.2),
}


SWEEP_SECONDS = 3.0


REFERENCE_TIMESTEP = 1e-4


def simulate(cfg: SimConfig, velocity, move_s: float, hold_s: float):
  """Keypoints (T, K, 2) and wrench (T, 3) at control instants; None if it blew up."""
  model = scene.build_model(cfg)
  bend = cfg.reset_bend
  pose0 = arc_tip_pose(cfg, bend)[None]
  qpos0 = np.concatenate([np.full((1, cfg.n_capsules), bend / cfg.n_capsules),
                          pose0 - np.array([cfg.length, 0.0, 0.0])], axis=1)
  n_move = int(round(move_s / cfg.control_dt))
  n_hold = int(round(hold_s / cfg.control_dt))
  actions = np.zeros((1, n_move + n_hold, 3))
  actions[0, :n_move] = velocity
  controls = reference.servo_controls(cfg, actions)
  state0 = reference.initial_state(model, qpos0)
  t0 = time.perf_counter()
  states, _ = reference.rollout(model, state0, controls, nthread=1)
  wall = time.perf_counter() - t0
  n = cfg.n_substeps
  ends, wrench = reference.observe(model, states[0, n - 1::n], controls[0, n - 1::n])
  if not (np.isfinite(ends).all() and np.isfinite(wrench).all()):
    return None
  lo, hi, frac = scene.keypoint_weights(cfg)
  frac = frac[:, None].astype(np.float64)
  keypoints = (1 - frac) * ends[:, lo] + frac * ends[:, hi]
  commanded = pose0[0, :2] + np.cumsum(actions[0], axis=0)[:, :2] * cfg.control_dt
  weld = np.linalg.norm(ends[:, -1] - commanded, axis=-1)
  # MuJoCo resets silently after a bad acceleration; a weld error above 2 cm catches it.
  if weld.max() > cfg.max_weld_error:
    return None
  return {"keypoints": keypoints, "wrench": wrench, "weld_error": weld, "wall_s": wall}


def timestep_study(base: SimConfig) -> list[dict]:
  rows = []
  variants = [("euler", True), ("euler", False), ("implicitfast", True)]
  for name, velocity in SWEEPS.items():
    ref_cfg = dataclasses.replace(base, timestep=REFERENCE_TIMESTEP,
                                  weld_solref=(2 * REFERENCE_TIMESTEP, 1.0))
    ref = simulate(ref_cfg, velocity, SWEEP_SECONDS, 0.0)
    force_scale = np.abs(ref["wrench"][:, :2]).max()
    moment_scale = np.abs(ref["wrench"][:, 2]).max()
    for integrator, implicit in variants:
      for h in (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05):
        cfg = dataclasses.replace(base, timestep=h, weld_solref=(2 * h, 1.0),
                                  integrator=integrator, implicit_damping=implicit)
        out = simulate(cfg, velocity, SWEEP_SECONDS, 0.0)
        row = {"sweep": name, "integrator": integrator, "implicit_damping": implicit,
               "timestep": h, "substeps_per_control_step": cfg.n_substeps,
               "stable": out is not None}
        if out is not None:
          row.update({
              "max_keypoint_error_mm": 1e3 * float(
                  np.linalg.norm(out["keypoints"] - ref["keypoints"], axis=-1).max()),
              "max_force_error_rel": float(
                  np.abs(out["wrench"][:, :2] - ref["wrench"][:, :2]).max() / force_scale),
              "max_moment_error_rel": float(
                  np.abs(out["wrench"][:, 2] - ref["wrench"][:, 2]).max() / moment_scale),
              "max_weld_error_mm": 1e3 * float(out["weld_error"].max()),
              "c_wall_s_per_sim_s": out["wall_s"] / SWEEP_SECONDS,
          })
        rows.append(row)
        print(row, flush=True)
  return rows


def settling(cfg: SimConfig, hold_s: float = 60.0) -> list[dict]:
  rows = []
  for name, velocity in SWEEPS.items():
    out = simulate(cfg, velocity, SWEEP_SECONDS, hold_s)
    n_move = int(round(SWEEP_SECONDS / cfg.control_dt))
    kp = out["keypoints"][n_move - 1:]  # from the instant the end-effector stops
    final = kp[-1]
    dist = np.linalg.norm(kp - final, axis=-1).max(axis=-1)
    speed = np.linalg.norm(np.diff(kp, axis=0), axis=-1).max(axis=-1) / cfg.control_dt

    def first_below(x, thresh):
      above = np.nonzero(x > thresh)[0]
      i = 0 if above.size == 0 else above[-1] + 1
      return None if i >= len(x) - 1 else float(i * cfg.control_dt)

    rows.append({
        "sweep": name, "hold_s": hold_s,
        "creep_at_stop_mm": 1e3 * float(dist[0]),
        "settle_to_1mm_s": first_below(dist, 1e-3),
        "settle_to_0.1mm_s": first_below(dist, 1e-4),
        "speed_below_settle_tol_s": first_below(speed, cfg.settle_tol),
        "residual_speed_at_end_m_per_s": float(speed[-1]),
    })
    print(rows[-1], flush=True)
  return rows


def sim_study(cfg: Config, workdir: Path) -> dict:
  sim = cfg.sim
  result = {
      "provenance": provenance(),
      "config": dataclasses.asdict(sim),
      "relaxation_time_s": sim.relaxation_time,
      "reference_timestep": REFERENCE_TIMESTEP,
      "sweeps": {k: list(v) for k, v in SWEEPS.items()},
      "sweep_seconds": SWEEP_SECONDS,
      "metric_definitions": {
          "max_keypoint_error_mm": "largest distance of any keypoint from the reference's, over "
                                   "all control instants of the sweep",
          "max_force_error_rel": "largest |F - F_ref| over the sweep / largest |F_ref| component",
          "max_weld_error_mm": "largest distance between the rod tip and the end-effector",
          "settle_to_1mm_s": "time after the end-effector stops until every keypoint stays "
                             "within 1 mm of its position at the end of the hold",
      },
      "timestep_study": timestep_study(sim),
      "settling": settling(sim),
  }
  workdir.mkdir(parents=True, exist_ok=True)
  write_json(workdir / "sim_study.json", result)
  return result
