"""The equilibrium dataset: settled states of the rod, for the static P2FT and F2PT.

The planner maps wrenches to shapes through static equilibria, but the representation
transformers of the paper are trained on moving rods, whose clamp wrench carries a
viscous part (every bending mode creeps with a 4 s time constant under the paper's
damping). This dataset holds what the planner needs instead: end poses drawn from the
data policy's workspace (:func:`dlom_jax.data.policy.sample_destination`), each reached
from a settled arc along a straight line in pose space and then held still until the
rod stops (:meth:`dlom_jax.sim.DLOEnv.settle`, with the near-critical damping under
which the equilibrium helper settles: the rest shape does not depend on damping).

* Paths differ: each equilibrium starts from an arc turning by ±U(data.reset_bend_min,
  data.reset_bend_max), so one end pose can be reached on different branches of the
  elastica. A fraction ``equilibria.shared_pose_fraction`` of the samples come in pairs
  that share an end pose but start from different arcs; the summary reports how often
  the two end on different equilibria.
* One program shape: every path is at most ``equilibria.move_steps`` control steps of
  gripper travel at u_max (a start arc is redrawn until it fits), then
  ``equilibria.settle_steps`` of holding still, so every chunk runs the same compiled
  program.
* Item i's randomness comes from ``equilibria.seed`` and i alone, so a resumed or
  re-chunked collection gives the same data. The seed is its own: the task suites and
  PPO's training pool draw their poses from other seeds.
* Without a GPU, ``equilibria.source = "exact"`` finds the same paths' equilibria by the
  static map's continuation (:func:`dlom_jax.sim.statics.follow_path`) in minutes on a
  CPU. It reaches the committed suites' MJX equilibria to 0.01 mm (median) where the path
  does not cross a fold; where it does, the simulator's rod snaps to another branch that
  the continuation cannot follow, and the item is dropped.

The dataset is the trajectory dataset's format (:mod:`dlom_jax.data.dataset`: a manifest
with the config and each chunk's SHA-256, atomic chunk writes, resume, seeded splits) of
kind ``equilibria``: per item keypoints (K, 2), wrench (3,), ee_pose (3,), the hinge
angles qpos (N,), the start arc's bend, the partner of a shared pose (-1 for none) and
the ``settled`` and ``unstable`` flags. Only settled, stable items enter the splits.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from dlom_jax.config import Config
from dlom_jax.data.collect import TRAJ_AXIS, stream_chunks, trajectory_keys, trajectory_mesh
from dlom_jax.data.dataset import DatasetWriter, field_specs
from dlom_jax.data.policy import sample_destination
from dlom_jax.sim import DLOEnv, arc_tip_pose, travel_steps

KIND = "equilibria"


def sample_targets(env: DLOEnv, cfg: Config) -> dict[str, np.ndarray]:
  """Every item's end pose (n, 3), start arc's bend (n,) and pose partner (n,), from the seed.

  Pairs (2j, 2j + 1) for 2j < 2 * round(shared_pose_fraction * n / 2) share the first
  one's pose; the second starts from an arc bent the other way where that fits the
  travel bound, else from another bend of the same side. An arc turns toward the end
  angle (the side the gripper turns least from) unless that side cannot reach the pose
  within ``equilibria.move_steps``.
  """
  ec, dc = cfg.equilibria, cfg.data
  n = ec.n_equilibria
  keys = trajectory_keys(ec.seed, 0, n)
  poses = np.asarray(jax.vmap(lambda k: sample_destination(k, dc, env))(keys), np.float64)
  n_pairs = int(round(ec.shared_pose_fraction * n / 2))
  partner = np.full(n, -1, np.int32)
  first, second = np.arange(0, 2 * n_pairs, 2), np.arange(1, 2 * n_pairs, 2)
  poses[second] = poses[first]
  partner[first], partner[second] = second, first
  rng = np.random.default_rng([ec.seed, 7])
  lo, hi = dc.reset_bend_min, dc.reset_bend_max
  # The side of the arc: toward the end angle, where the gripper needs to turn least;
  # the second of a pair tries the other side first.
  side = np.where(np.abs(poses[:, 2]) > 0.3, np.sign(poses[:, 2]), rng.choice([-1.0, 1.0], n))
  side[second] = -side[first]
  bends = np.zeros(n)
  todo = np.ones(n, bool)
  for attempt in range(64):
    if attempt == 32:  # that side does not fit (a pair's second: take the first's side)
      side[todo] *= -1
    trial = side * rng.uniform(lo, hi, n)
    start = np.stack([arc_tip_pose(env.cfg, b) for b in trial[todo]])
    fits = travel_steps(start, poses[todo], env.cfg) <= ec.move_steps
    idx = np.nonzero(todo)[0]
    bends[idx[fits]] = trial[idx[fits]]
    todo[idx[fits]] = False
    if not todo.any():
      break
  if todo.any():
    raise ValueError(f"equilibria.move_steps={ec.move_steps}: {int(todo.sum())} poses, e.g. "
                     f"{poses[todo][0].round(3).tolist()}, cannot be reached from any start arc "
                     "within it; raise it")
  return {"ee_pose": poses, "start_bend": bends, "partner": partner}


def exact_program(env: DLOEnv, cfg: Config):
  """:func:`equilibrium_program`'s outputs by the static map's continuation along the same
  paths (``equilibria.source = "exact"``): no simulator, no settling. An item is
  ``settled`` when every step of the continuation converged and the end is stable;
  ``unstable`` when it diverged (a path across a fold)."""
  from dlom_jax.sim import statics

  sim = env.cfg

  def fn(poses, bends):
    wrench, ok = statics.follow_path(sim, bends, poses, cfg.equilibria.move_steps)
    shape = statics.static_chain(sim, wrench)
    q = jnp.diff(shape.headings, axis=-1, prepend=jnp.zeros_like(shape.headings[..., :1]))
    finite = jnp.isfinite(wrench).all(-1)
    return {"keypoints": shape.keypoints, "wrench": wrench, "ee_pose": shape.ee_pose,
            "qpos": q, "settled": ok & finite, "unstable": ~finite}

  return jax.jit(fn)


def equilibrium_program(env: DLOEnv, cfg: Config, mesh=None):
  """``jit((poses (B, 3), bends (B,)) -> dict of arrays)``, the batch sharded over ``mesh``."""
  ec = cfg.equilibria
  damping = env.critical_damping()
  n_steps = ec.move_steps + 1 + ec.settle_steps  # one more: arrive, then hold

  def one(pose, bend):
    start = env.reset(bend=bend, forward=False)
    state, settled = env.settle(start, n_steps, damping=damping,
                                policy=lambda s: env.move_command(s, pose))
    arrived = jnp.max(jnp.abs(state.ee_pose - pose)) < 1e-4
    return {"keypoints": state.keypoints, "wrench": state.wrench, "ee_pose": state.ee_pose,
            "qpos": state.data.qpos[:env.cfg.n_capsules], "settled": settled & arrived,
            "unstable": state.unstable}

  fn = jax.vmap(one)
  if mesh is None:
    return jax.jit(fn)
  sharding = NamedSharding(mesh, PartitionSpec(TRAJ_AXIS))
  return jax.jit(fn, in_shardings=(sharding, sharding), out_shardings=sharding)


@dataclasses.dataclass
class EquilibriaStats:
  """Wall-clock seconds of one :func:`collect_equilibria` call; compile is separate."""

  sample_s: float = 0.0  # drawing the poses and start arcs (host)
  compile_s: float = 0.0  # tracing, lowering and the XLA compile (or its cache load)
  simulate_write_s: float = 0.0  # all chunks: simulation overlapped with writing
  total_s: float = 0.0
  chunks_written: int = 0
  chunks_resumed: int = 0
  chunk_equilibria: int = 0
  n_devices: int = 1
  physics_steps_per_item: int = 0


def collect_equilibria(cfg: Config, path: str | Path, *, progress: bool = True,
                       devices: Optional[Sequence[jax.Device]] = None,
                       max_chunks: Optional[int] = None) -> EquilibriaStats:
  """Collects ``equilibria.n_equilibria`` settled states into the dataset at ``path``.

  Resumes a partial dataset of the same config from its last complete chunk and does
  nothing for a complete one; ``max_chunks`` stops after that many new chunks.
  """
  t_start = time.perf_counter()
  stats = EquilibriaStats()
  ec = cfg.equilibria
  writer = DatasetWriter(path, cfg, kind=KIND)
  if ec.source == "mjx":  # the continuation simulates nothing
    stats.physics_steps_per_item = (ec.move_steps + 1 + ec.settle_steps) * cfg.sim.n_substeps
  if writer.complete:
    stats.total_s = time.perf_counter() - t_start
    return stats
  env = DLOEnv(cfg.sim)
  targets = sample_targets(env, cfg)
  stats.sample_s = time.perf_counter() - t_start
  mesh = trajectory_mesh(devices)
  n_dev = mesh.devices.size
  per_file = min(ec.chunk_equilibria, ec.n_equilibria)
  size = -(-per_file // n_dev) * n_dev
  n_chunks = -(-ec.n_equilibria // per_file)
  todo = list(range(writer.chunks_done, n_chunks))[:max_chunks]
  stats.chunks_resumed, stats.chunk_equilibria, stats.n_devices = writer.chunks_done, size, n_dev
  if not todo:
    if writer.chunks_done == n_chunks:
      writer.finalize()
    stats.total_s = time.perf_counter() - t_start
    return stats
  sharding = NamedSharding(mesh, PartitionSpec(TRAJ_AXIS))
  t0 = time.perf_counter()
  program = (equilibrium_program(env, cfg, mesh) if ec.source == "mjx"
             else exact_program(env, cfg))
  compiled = program.lower(
      jax.ShapeDtypeStruct((size, 3), jnp.float32, sharding=sharding),
      jax.ShapeDtypeStruct((size,), jnp.float32, sharding=sharding)).compile()
  stats.compile_s = time.perf_counter() - t0
  specs = field_specs(cfg, KIND)

  def inputs(chunk: int):
    idx = np.arange(chunk * per_file, chunk * per_file + size) % ec.n_equilibria  # pad: wrap
    return (jax.device_put(jnp.asarray(targets["ee_pose"][idx], jnp.float32), sharding),
            jax.device_put(jnp.asarray(targets["start_bend"][idx], jnp.float32), sharding))

  def write(chunk: int, out: dict) -> None:
    first = chunk * per_file
    count = min(per_file, ec.n_equilibria - first)
    host = {k: np.asarray(v[:count]) for k, v in out.items()}
    host["start_bend"] = targets["start_bend"][first:first + count]
    host["partner"] = targets["partner"][first:first + count]
    host = {k: host[k].astype(specs[k][1]) for k in specs}
    writer.write_chunk(chunk, first, host)
    stats.chunks_written += 1

  from tqdm.auto import tqdm
  bar = tqdm(total=len(todo), disable=not progress, desc=f"equilibria {Path(path).name}",
             unit="chunk", dynamic_ncols=True)
  t_loop = time.perf_counter()
  stream_chunks(todo, lambda c: compiled(*inputs(c)), write, lambda c: bar.update(1))
  bar.close()
  stats.simulate_write_s = time.perf_counter() - t_loop
  if writer.chunks_done == n_chunks:
    writer.finalize()
  stats.total_s = time.perf_counter() - t_start
  return stats


def interpolated_task_wrenches(suites: dict, n_waypoints: int = 4) -> np.ndarray:
  """The wrenches a force-space planner visits on the suites' tasks: every start and
  target, and the linear interpolation's interior waypoints, (M, 3)."""
  out = []
  for s in suites.values():
    w0, w1 = s.start_wrench.astype(np.float64), s.target_wrench.astype(np.float64)
    out += [w0, w1] + [w0 + (k / n_waypoints) * (w1 - w0) for k in range(1, n_waypoints)]
  return np.concatenate(out)


def _nearest_distance(queries: np.ndarray, points: np.ndarray, scale: np.ndarray,
                      batch: int = 512) -> np.ndarray:
  """Distance (in units of ``scale``) from each query (Q, 3) to its nearest point (P, 3)."""
  q, p = queries / scale, points / scale
  out = []
  for i in range(0, len(q), batch):
    d = np.sum(np.square(q[i:i + batch, None] - p[None]), axis=-1)
    out.append(np.sqrt(d.min(axis=1)))
  return np.concatenate(out)


def summarise(ds, suites: dict | None = None) -> dict:
  """Counts, coverage and checks of an equilibrium dataset ``ds`` (see the module doc).

  ``suites`` (the task suites) adds how well the dataset covers the wrenches the planner
  visits on them: the fraction inside the dataset's 0.5-99.5 percentile box, and the
  distance to the nearest equilibrium in wrench space (in units of the dataset's standard
  deviation) against the same distance between the dataset's own held-out items.
  """
  from dlom_jax.data.coverage import _pct, self_intersects, turning_angle
  from dlom_jax.sim import statics

  cfg = ds.config
  valid = ds.valid_trajectories()
  kp, wrench, pose = ds["keypoints"][valid], ds["wrench"][valid], ds["ee_pose"][valid]
  radius = np.hypot(pose[:, 0], pose[:, 1]) / cfg.sim.length
  partner = ds["partner"]
  both = np.nonzero((partner >= 0) & (np.arange(len(partner)) < partner))[0]
  both = both[np.isin(both, valid) & np.isin(partner[both], valid)]
  apart = np.sqrt(np.mean(np.sum(np.square(ds["keypoints"][both]
                                           - ds["keypoints"][partner[both]]), -1), -1))
  # The exact static map of each stored wrench against the stored shape: how settled the
  # data is (a subset keeps this cheap).
  check = valid[np.linspace(0, len(valid) - 1, min(len(valid), 2_000)).astype(int)]
  exact = np.asarray(statics.keypoints_from_wrench(cfg.sim, ds["wrench"][check]))
  gap = np.linalg.norm(exact - ds["keypoints"][check], axis=-1).mean(-1)
  out = {
      "n_equilibria": int(ds.n_trajectories), "n_valid": int(len(valid)),
      "n_unsettled": int((~ds["settled"] & ~ds["unstable"]).sum()),
      "n_unstable": int(ds["unstable"].sum()),
      "split_sizes": {k: int(len(v)) for k, v in ds.splits().items()},
      "ee_radius_over_length": _pct(radius), "ee_theta_rad": _pct(pose[:, 2]),
      "turning_angle_rad": _pct(turning_angle(kp)),
      "fraction_self_intersecting": float(self_intersects(kp).mean()),
      "wrench": {name: _pct(wrench[:, i]) for i, name in enumerate(("Fx", "Fy", "Mz"))},
      "shared_pose_pairs": {
          "n": int(len(both)),
          "fraction_on_different_equilibria": float((apart > 0.01).mean()) if len(both) else None,
          "keypoint_rmse_mm_between_them": _pct(1e3 * apart) if len(both) else None},
      "exact_map_check": {
          "n": int(len(check)),
          "mean_keypoint_error_mm": _pct(1e3 * gap),
          "fraction_within_0.1_mm": float((gap < 1e-4).mean())},
      "definitions": {
          "n_valid": "settled (keypoint speed below sim.settle_tol, the gripper at its pose) "
                     "and stable (no torn weld, nothing non-finite): the items in the splits",
          "shared_pose_pairs": "pairs of items with the same end pose reached from different "
                               "start arcs; different equilibria: keypoint RMSE above 10 mm",
          "exact_map_check": "mean keypoint distance between a stored shape and the exact "
                             "static map's shape at its stored wrench (dlom_jax.sim.statics)",
      },
  }
  if suites:
    visited = interpolated_task_wrenches(suites)
    lo, hi = np.percentile(wrench, 0.5, axis=0), np.percentile(wrench, 99.5, axis=0)
    scale = wrench.std(0)
    test = ds.splits()["test"]
    train = ds.splits()["train"]
    inside = np.all((visited >= lo) & (visited <= hi), axis=-1)
    near = _nearest_distance(visited, ds["wrench"][train], scale)
    own = _nearest_distance(ds["wrench"][test][:2_000], ds["wrench"][train], scale)
    out["task_wrench_coverage"] = {
        "n_visited": int(len(visited)),
        "fraction_inside_the_datasets_p0.5_p99.5_box": float(inside.mean()),
        "nearest_training_equilibrium_in_std": _pct(near),
        "heldout_nearest_training_equilibrium_in_std": _pct(own),
        "definition": "the wrenches the planner visits on the task suites (starts, targets and "
                      "the 3 interior waypoints of a 4-waypoint linear interpolation), against "
                      "the training equilibria's wrenches, per component scaled by their std"}
  return out
