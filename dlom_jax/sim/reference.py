"""The same scene and control step in C MuJoCo, for validation and benchmarks.

``mujoco.rollout`` steps many rollouts on a thread pool; the end-effector path enters
as per-physics-step servo targets, exactly as :meth:`DLOEnv.step` sets them.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from dlom_jax.config import SimConfig

_CTRL_SPEC = mujoco.mjtState.mjSTATE_CTRL
_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


def servo_controls(cfg: SimConfig, actions: np.ndarray) -> np.ndarray:
  """Per-physics-step velocity commands (B, T * n_substeps, 3) for actions (B, T, 3).

  Mirrors DLOEnv.step without the workspace projection: actions are clipped to u_max
  and held over the control step.
  """
  actions = np.clip(actions, -np.asarray(cfg.u_max), np.asarray(cfg.u_max))
  return np.repeat(actions, cfg.n_substeps, axis=1)


def initial_state(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
  """Full physics state (B, nstate) at rest for joint positions (B, nq), end-effector included."""
  data = mujoco.MjData(model)
  out = []
  for q in qpos:
    mujoco.mj_resetData(model, data)
    data.qpos[:] = q
    mujoco.mj_forward(model, data)
    state = np.empty(mujoco.mj_stateSize(model, _STATE_SPEC))
    mujoco.mj_getState(model, data, state, _STATE_SPEC)
    out.append(state)
  return np.stack(out)


def rollout(model: mujoco.MjModel, state0: np.ndarray, controls: np.ndarray,
            nthread: int | None = None, datas=None) -> tuple[np.ndarray, np.ndarray]:
  """Runs controls (B, S, nu) (the velocity commands [dx, dy, dtheta], one row per physics
  step) from states (B, nstate) on ``nthread`` threads.

  Returns (states (B, S, nstate), sensordata (B, S, nsensordata)) after every physics step.
  """
  nthread = os.cpu_count() if nthread is None else nthread
  if datas is None:
    datas = [mujoco.MjData(model) for _ in range(max(1, nthread))]
  return mj_rollout.rollout(model, datas, state0, controls, control_spec=_CTRL_SPEC)


def observe(model: mujoco.MjModel, states: np.ndarray,
            controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Capsule end points (..., n_capsules + 1, 2) and wrench (..., 3) of states (..., nstate).

  ``controls`` (..., 3) are the velocity commands in force at each state. Runs a forward
  pass at each state, as DLOEnv.step does at the end of a control step.
  """
  data = mujoco.MjData(model)
  tip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tip")
  seg0 = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "seg0")
  flat = states.reshape(-1, states.shape[-1])
  ends, wrench = [], []
  for state, ctrl in zip(flat, controls.reshape(-1, controls.shape[-1])):
    mujoco.mj_setState(model, data, state, _STATE_SPEC)
    data.ctrl[:] = ctrl
    mujoco.mj_forward(model, data)
    n = model.nq - 3
    ends.append(np.concatenate([data.xpos[seg0:seg0 + n, :2],
                                data.site_xpos[tip:tip + 1, :2]]))
    wrench.append(data.sensordata[[0, 1, 5]].copy())
  lead = states.shape[:-1]
  return np.stack(ends).reshape(lead + (model.nq - 2, 2)), np.stack(wrench).reshape(lead + (3,))
