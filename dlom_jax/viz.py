"""Plots and animations of rods and shape-control episodes (matplotlib)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def animate_episode(keypoints: np.ndarray, target: np.ndarray, path: str | Path, *,
                    start: np.ndarray | None = None, waypoints: np.ndarray | None = None,
                    waypoint_index: np.ndarray | None = None, rmse: np.ndarray | None = None,
                    title: str = "", fps: int = 20, stride: int = 2) -> Path:
  """Writes a GIF of one episode: the rod, the target, the waypoints and the gripper.

  keypoints (T, K, 2) per control step, target (K, 2); optional start (K, 2),
  waypoints (W, K, 2) with the index in use per step (T,), rmse (T,) in m. Every
  ``stride``-th step becomes a frame. The GIF is written atomically.
  """
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  from matplotlib.animation import FuncAnimation, PillowWriter

  from dlom_jax.utils import publish

  frames = np.arange(0, len(keypoints), stride)
  every = np.concatenate([keypoints.reshape(-1, 2), target] +
                         ([] if waypoints is None else [waypoints.reshape(-1, 2)]))
  lo, hi = every.min(0) - 0.05, every.max(0) + 0.05
  fig, ax = plt.subplots(figsize=(4.5, 4.5))
  ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal", xlabel="x (m)", ylabel="y (m)")
  if start is not None:
    ax.plot(*start.T, "-", color="0.75", lw=1, label="start")
  ax.plot(*target.T, "k--", lw=1.5, label="target")
  way_line, = ax.plot([], [], ":", color="tab:orange", lw=1.5, label="waypoint")
  rod, = ax.plot([], [], "o-", color="tab:blue", lw=2, ms=3, label="rod")
  grip, = ax.plot([], [], "s", color="tab:red", ms=8, label="end-effector")
  ax.plot([0], [0], "k^", ms=8)  # the clamp
  text = ax.set_title(title)
  ax.legend(loc="lower left", fontsize=7)

  def draw(t):
    rod.set_data(*keypoints[t].T)
    grip.set_data([keypoints[t, -1, 0]], [keypoints[t, -1, 1]])
    if waypoints is not None and waypoint_index is not None:
      way_line.set_data(*waypoints[int(waypoint_index[t])].T)
    label = f"{title}  step {t + 1}"
    if rmse is not None:
      label += f"  RMSE {1e3 * rmse[t]:.0f} mm"
    text.set_text(label)
    return rod, grip, way_line, text

  anim = FuncAnimation(fig, draw, frames=frames, blit=False)
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.stem}.tmp.gif")
  try:
    anim.save(tmp, writer=PillowWriter(fps=fps))
    publish(tmp, path)  # renamed into place only once complete
  finally:
    plt.close(fig)
    tmp.unlink(missing_ok=True)
  return path
