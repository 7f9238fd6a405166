"""Short simulator demo: move the end-effector, watch shapes and the clamp wrench.

One jitted program rolls out the same end-effector motion on three rods of different
stiffness (vmap over physical parameters); the equilibrium helper then settles the rod
at a target pose. Writes ``sim_demo.json`` and ``sim_demo.png`` to the workdir.
``python -m experiments.sim_demo`` is its command line.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax.sim import DLOEnv, raise_if_unstable
from dlom_jax.utils import provenance, save_figure, write_json


STIFFNESS_SCALES = (0.5, 1.0, 2.0)


def demo_actions(n_steps: int, u_max) -> jnp.ndarray:
  """A smooth sweep: inward and around, then back, within u_max."""
  t = jnp.linspace(0.0, 2 * jnp.pi, n_steps)
  u = jnp.stack([-0.8 * jnp.cos(t / 2), 0.8 * jnp.sin(t), 0.8 * jnp.cos(t)], axis=-1)
  return u * jnp.asarray(u_max)


def sim_demo(cfg, workdir: Path, n_steps: int = 60) -> dict:
  env = DLOEnv(cfg.sim)
  stiffness = jnp.asarray(STIFFNESS_SCALES) * cfg.sim.bending_stiffness
  actions = demo_actions(n_steps, cfg.sim.u_max)

  def one(k):
    model = env.with_params(stiffness=k)
    return env.rollout(env.reset(model), actions, model)[1]

  rollout = jax.jit(jax.vmap(one))
  t0 = time.perf_counter()
  traj = jax.block_until_ready(rollout(stiffness))
  first_call = time.perf_counter() - t0
  t0 = time.perf_counter()
  traj = jax.block_until_ready(rollout(stiffness))
  steady = time.perf_counter() - t0
  raise_if_unstable(traj, "demo rollout")

  target = np.asarray(traj.ee_pose[1, -1])
  t0 = time.perf_counter()
  settled = env.equilibrium(target)
  equilibrium_s = time.perf_counter() - t0
  creep_mm = 1e3 * float(np.linalg.norm(np.asarray(settled.keypoints - traj.keypoints[1, -1]),
                                        axis=-1).max())

  summary = {
      "provenance": provenance(),
      "n_capsules": cfg.sim.n_capsules, "n_keypoints": cfg.sim.n_keypoints,
      "control_steps": n_steps, "stiffness_scales": list(STIFFNESS_SCALES),
      "compile_and_first_run_s": first_call, "rollout_s": steady,
      "final_wrench": np.asarray(traj.wrench[:, -1]).tolist(),
      "final_ee_pose": np.asarray(traj.ee_pose[:, -1]).tolist(),
      "equilibrium_s": equilibrium_s,
      "equilibrium_wrench": np.asarray(settled.wrench).tolist(),
      "creep_after_stop_mm": creep_mm,
  }
  workdir.mkdir(parents=True, exist_ok=True)
  write_json(workdir / "sim_demo.json", summary)
  _plot(traj, settled, cfg, workdir / "sim_demo.png")
  return summary


def _plot(traj, settled, cfg, path: Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, (ax, axw) = plt.subplots(1, 2, figsize=(11, 4.5))
  kp = np.asarray(traj.keypoints[1])
  for i in range(0, len(kp), max(1, len(kp) // 6)):
    ax.plot(kp[i, :, 0], kp[i, :, 1], "o-", ms=3, color=plt.cm.viridis(i / len(kp)))
  eq = np.asarray(settled.keypoints)
  ax.plot(eq[:, 0], eq[:, 1], "k--", lw=1.5, label="settled at the final pose")
  ee = np.asarray(traj.ee_pose[1])
  ax.plot(ee[:, 0], ee[:, 1], "r-", lw=1, label="end-effector path")
  ax.plot(0, 0, "ks", ms=8, label="clamp + F/T sensor")
  ax.set_aspect("equal")
  ax.set_title(f"keypoints over time (k = E I / l_seg, {cfg.sim.n_capsules} capsules)")
  ax.legend(fontsize=8)
  t = np.arange(1, kp.shape[0] + 1) * cfg.sim.control_dt
  for j, scale in enumerate(STIFFNESS_SCALES):
    w = np.asarray(traj.wrench[j])
    axw.plot(t, w[:, 0], color=f"C{j}", ls="-", label=f"Fx, {scale}k")
    axw.plot(t, w[:, 1], color=f"C{j}", ls="--", label=f"Fy, {scale}k")
  axw.set_xlabel("time (s)")
  axw.set_ylabel("force on the rod at the clamp (N)")
  axw.legend(fontsize=7, ncol=3)
  fig.tight_layout()
  save_figure(fig, path, dpi=120)
