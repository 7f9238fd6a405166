"""The shape-control task suite: pairs of (initial shape, target shape), from a seed.

Both shapes of a task are static equilibria of the simulated rod
(:meth:`dlom_jax.sim.DLOEnv.equilibria`), with the end-effector at poses drawn from
the data policy's workspace (:func:`dlom_jax.data.policy.sample_destination`), so
every target is reachable and lies where the models were trained. A pool of such
poses is drawn once, each with a neighbour a small random move (``tasks.small_move``)
away. Tasks are ordered pairs of their equilibria, classed by how far apart the two
shapes are (RMSE over the keypoints, the paper's metric):

* **large** deformation: RMSE >= ``tasks.large_min_rmse`` (0.15 m by default, 15% of
  the rod's length);
* **small** deformation: ``tasks.small_min_rmse`` <= RMSE <= ``tasks.small_max_rmse``
  (0.015 to 0.05 m): already near the goal, yet not within the 0.01 m success band.

Every task can be done within an episode: moving the gripper straight from the start
pose to the target's at u_max takes at most ``tasks.max_travel_steps`` control steps
(100, half of the paper's 200; :func:`travel_steps`).

The ``paper`` suite has the paper's 8 large and 2 small tasks; the ``extended`` suite
(100 by default, a fifth of them small) uses other pairs, for statistics. A suite is
saved as one ``.npz`` holding the shapes, wrenches, poses and the simulator state at
the start, with the config that made it, and reloads without the simulator.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax.config import (Config, ConfigError, SimConfig, TasksConfig, as_saved,
                             section_differences, to_dict)
from dlom_jax.sim import DLOEnv, State, statics, travel_steps, workspace_radius
from dlom_jax.utils import atomic_file, differences, non_finite_rows

SCHEMA_VERSION = 2  # 2: neighbours drawn from their own stream (draw_equilibria)
ARRAYS = ("start_qpos", "start_qvel", "start_ee_pose", "start_keypoints", "start_wrench",
          "target_keypoints", "target_wrench", "target_ee_pose", "large", "initial_rmse")


class TaskError(ValueError):
  """A malformed or infeasible target, or a task file that does not fit the config."""


@dataclasses.dataclass(frozen=True)
class TaskSuite:
  """B tasks; every array has a leading task axis."""

  name: str
  start_qpos: np.ndarray  # (B, nq)
  start_qvel: np.ndarray  # (B, nv)
  start_ee_pose: np.ndarray  # (B, 3)
  start_keypoints: np.ndarray  # (B, K, 2)
  start_wrench: np.ndarray  # (B, 3)
  target_keypoints: np.ndarray  # (B, K, 2)
  target_wrench: np.ndarray  # (B, 3)
  target_ee_pose: np.ndarray  # (B, 3)
  large: np.ndarray  # (B,) bool: large deformation (else small)
  initial_rmse: np.ndarray  # (B,) m, start to target

  def __len__(self) -> int:
    return len(self.large)

  def take(self, idx) -> "TaskSuite":
    return dataclasses.replace(self, **{f: getattr(self, f)[idx] for f in ARRAYS})

  def digest(self) -> str:
    """A short hash of the tasks' arrays (the first 16 hex digits of their SHA-256): two
    results files with the same digest ran the same tasks, bit for bit."""
    h = hashlib.sha256()
    for f in ARRAYS:
      a = np.ascontiguousarray(getattr(self, f))
      h.update(f"{f}{a.dtype.str}{a.shape}".encode())
      h.update(a.tobytes())
    return h.hexdigest()[:16]

  def start_states(self, env: DLOEnv) -> State:
    """The batch of start states (leading axis B), ready for ``env.step``."""
    return jax.vmap(env.state_from)(self.start_qpos, self.start_qvel, self.start_ee_pose,
                                    self.start_keypoints, self.start_wrench)


def same_tasks(suites_of_parts: list[dict]) -> dict[str, str]:
  """Each suite's digest (:meth:`TaskSuite.digest`) over the ``suites`` entries of several
  results files, refusing parts whose recorded digests differ; a part written before the
  digest records none and is not compared."""
  seen: dict[str, tuple[int, str]] = {}
  for i, suites in enumerate(suites_of_parts):
    for name, entry in suites.items():
      digest = entry.get("digest")
      if digest is not None and seen.setdefault(name, (i, digest))[1] != digest:
        raise ValueError(f"parts ran different {name} suites: part {i} ran other {name} tasks "
                         f"than part {seen[name][0]} (digest {digest}, not {seen[name][1]})")
  return {name: digest for name, (_, digest) in seen.items()}


def join_suites(suites: dict[str, TaskSuite]) -> TaskSuite:
  """The suites' tasks end to end, in the dict's order (to run them as one batch)."""
  return TaskSuite("all", **{f: np.concatenate([getattr(s, f) for s in suites.values()])
                             for f in ARRAYS})


def select_suites(suites: dict[str, TaskSuite], names) -> dict[str, TaskSuite]:
  """The suites named in ``names`` (e.g. ``control.suites``), in that order; a name the
  task file does not hold is an error, not skipped."""
  missing = [n for n in names if n not in suites]
  if missing:
    raise TaskError(f"no {', '.join(missing)} suite among the task file's {list(suites)}")
  return {n: suites[n] for n in names}


def suite_slices(suites: dict[str, TaskSuite]) -> dict[str, slice]:
  """Where each suite's tasks lie in :func:`join_suites` (name -> slice of the task axis)."""
  out, start = {}, 0
  for name, suite in suites.items():
    out[name] = slice(start, start + len(suite))
    start += len(suite)
  return out


def check_target(cfg: SimConfig, target: Any, stretch_tol: float = 0.05,
                 min_extent: float = 0.8) -> np.ndarray:
  """Validates a target shape for the rod of ``cfg``; returns it as (K, 2) float32.

  Raises TaskError naming the problem: wrong shape, non-finite values, a first
  keypoint away from the clamp, a keypoint spacing longer than the rod allows
  (``stretch_tol`` relative), a polyline shorter than ``min_extent`` of the rod
  (keypoint chords shorten only a little when the rod bends smoothly), a grasped end
  beyond the workspace radius, or a polyline that crosses itself.
  """
  k = cfg.n_keypoints
  arr = np.asarray(target, dtype=np.float64)
  if arr.shape != (k, 2):
    raise TaskError(f"target of shape {arr.shape}: expected ({k}, 2), the rod's {k} keypoints "
                    "(x, y) in metres")
  if not np.isfinite(arr).all():
    raise TaskError(f"target has non-finite values at keypoints "
                    f"{np.nonzero(~np.isfinite(arr).all(-1))[0].tolist()}")
  if np.linalg.norm(arr[0]) > 1e-3:
    raise TaskError(f"target's first keypoint {arr[0].tolist()} is not at the clamp (0, 0)")
  spacing = cfg.length / (k - 1)
  chords = np.linalg.norm(np.diff(arr, axis=0), axis=-1)
  if chords.max() > spacing * (1 + stretch_tol):
    i = int(chords.argmax())
    raise TaskError(f"target keypoints {i} and {i + 1} are {chords[i]:.4f} m apart; the rod "
                    f"({cfg.length} m, {k} keypoints) allows at most {spacing:.4f} m")
  if chords.sum() < min_extent * cfg.length:
    raise TaskError(f"target polyline is {chords.sum():.3f} m long; the rod is {cfg.length} m, "
                    "so this shape would need it to shrink")
  # The last keypoint is the grasped end, which the end-effector can bring no farther out.
  tip = float(np.hypot(*arr[-1]))
  if tip > workspace_radius(cfg) + 1e-6:
    raise TaskError(f"target is unreachable: its grasped end {arr[-1].tolist()} lies {tip:.4f} m "
                    f"from the clamp, beyond the workspace radius {workspace_radius(cfg):.4f} m "
                    "((1 - sim.workspace_margin) * sim.length)")
  if bool(statics.self_intersects(arr)):
    raise TaskError("target crosses itself: the rod cannot take a self-intersecting shape")
  return arr.astype(np.float32)


def feasible(start_pose: Any, target_pose: Any, cfg: Config) -> np.ndarray:
  """(...,) bool: the pair's gripper move fits ``control.tasks.max_travel_steps`` (0: any)."""
  limit = cfg.control.tasks.max_travel_steps
  steps = travel_steps(start_pose, target_pose, cfg.sim)
  return steps <= limit if limit else np.ones(steps.shape, bool)


def _rmse_matrix(shapes: np.ndarray) -> np.ndarray:
  d = shapes[:, None] - shapes[None]
  return np.sqrt(np.mean(np.sum(d**2, axis=-1), axis=-1))


def draw_equilibria(env: DLOEnv, cfg: Config, seed: int, n: int) -> dict[str, np.ndarray]:
  """2n settled shapes: n at poses from the data policy's workspace, then their neighbours.

  Returns arrays with a leading (2n,) axis: ``qpos``, ``qvel``, ``ee_pose``, ``keypoints``,
  ``wrench`` and ``ok`` (settled and stable). Neighbour i + n lies a random move of up to
  ``tasks.small_move`` from pose i. The task suites and the RL baseline's training tasks
  both come from here, with different seeds.
  """
  from dlom_jax.data.policy import sample_destination

  root = jax.random.PRNGKey(seed)
  keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.arange(n))
  base = np.asarray(jax.vmap(lambda k: sample_destination(k, cfg.data, env))(keys), np.float64)
  rng = np.random.default_rng([seed, 1])
  near = base + rng.uniform(-1, 1, base.shape) * np.asarray(cfg.control.tasks.small_move)
  near[:, 2] = np.clip(near[:, 2], -env.cfg.max_ee_angle, env.cfg.max_ee_angle)
  radius = np.linalg.norm(near[:, :2], axis=-1, keepdims=True)
  near[:, :2] *= np.minimum(1.0, workspace_radius(env.cfg) / radius)
  poses = np.concatenate([base, near])
  states, ok = (env.static_equilibria(poses) if cfg.control.tasks.source == "exact"
                else env.equilibria(poses))
  return {"qpos": np.asarray(states.data.qpos), "qvel": np.asarray(states.data.qvel),
          "ee_pose": np.asarray(states.ee_pose), "keypoints": np.asarray(states.keypoints),
          "wrench": np.asarray(states.wrench), "ok": ok}


def make_suites(env: DLOEnv, cfg: Config) -> dict[str, TaskSuite]:
  """Draws the ``paper`` and ``extended`` suites of ``cfg.control.tasks`` (deterministic)."""
  tc: TasksConfig = cfg.control.tasks
  pool = draw_equilibria(env, cfg, tc.seed, tc.pool)
  ok, kp = pool["ok"], pool["keypoints"]
  rmse_all = _rmse_matrix(kp)
  rng = np.random.default_rng(tc.seed)
  n = tc.pool
  cand = [(a, b) for a in range(n) for b in range(n) if a != b]  # base to base
  cand += [(a, a + n) for a in range(n)] + [(a + n, a) for a in range(n)]  # base and neighbour
  pose = pool["ee_pose"]
  fits = feasible(pose[:, None], pose[None], cfg)
  cand = [(a, b) for a, b in cand if ok[a] and ok[b] and fits[a, b]]
  i, j = (np.array([c[0] for c in cand], int), np.array([c[1] for c in cand], int))
  r = rmse_all[i, j]
  large = r >= tc.large_min_rmse
  small = (r >= tc.small_min_rmse) & (r <= tc.small_max_rmse)
  order = rng.permutation(len(i))
  large_pairs = [p for p in order if large[p]]
  small_pairs = [p for p in order if small[p]]
  n_ext_small = int(round(tc.n_extended * tc.extended_small_fraction))
  n_ext_large = tc.n_extended - n_ext_small
  need_large, need_small = tc.n_large + n_ext_large, tc.n_small + n_ext_small
  if len(large_pairs) < need_large or len(small_pairs) < need_small:
    raise TaskError(
        f"tasks.pool={tc.pool} gives {len(large_pairs)} large and {len(small_pairs)} small "
        f"pairs; the suites need {need_large} and {need_small}: raise tasks.pool or relax "
        "the RMSE bounds or tasks.max_travel_steps")
  picks = {"paper": large_pairs[:tc.n_large] + small_pairs[:tc.n_small],
           "extended": large_pairs[tc.n_large:need_large] + small_pairs[tc.n_small:need_small]}
  qpos, qvel, pose, wrench = pool["qpos"], pool["qvel"], pool["ee_pose"], pool["wrench"]
  suites = {}
  for name, pairs in picks.items():
    a, b = i[pairs], j[pairs]
    suites[name] = TaskSuite(
        name=name, start_qpos=qpos[a], start_qvel=qvel[a], start_ee_pose=pose[a],
        start_keypoints=kp[a], start_wrench=wrench[a], target_keypoints=kp[b],
        target_wrench=wrench[b], target_ee_pose=pose[b], large=large[pairs],
        initial_rmse=r[pairs].astype(np.float32))
  return suites


def _identity(cfg: Config) -> dict:
  return {"sim": to_dict(cfg.sim), "data": to_dict(cfg.data), "tasks": to_dict(cfg.control.tasks)}


def save_suites(path: str | Path, suites: dict[str, TaskSuite], cfg: Config) -> None:
  """Writes the suites to one ``.npz`` (atomic), with the config that drew them."""
  arrays = {f"{name}/{f}": getattr(s, f) for name, s in suites.items() for f in ARRAYS}
  meta = {"schema_version": SCHEMA_VERSION, "suites": list(suites), **_identity(cfg)}
  arrays["meta"] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8)
  with atomic_file(path, "wb") as f:
    np.savez(f, **arrays)


def load_suites(path: str | Path, cfg: Config) -> dict[str, TaskSuite]:
  """Reads suites written by :func:`save_suites`; refuses a file drawn for another config."""
  path = Path(path)
  if not path.exists():
    raise TaskError(f"{path}: no such task file; draw the suites by leaving --tasks out (they "
                    "are saved to WORKDIR/tasks.npz), or pass an existing file")
  try:
    with np.load(path) as z:
      meta = json.loads(bytes(z["meta"]).decode())
      arrays = {k: z[k] for k in z.files if k != "meta"}
  except Exception as e:  # a truncated or foreign file: name it
    raise TaskError(f"{path}: not a readable task file ({type(e).__name__}: {e})") from None
  if meta.get("schema_version") != SCHEMA_VERSION:
    raise TaskError(f"{path}: schema version {meta.get('schema_version')!r}, expected "
                    f"{SCHEMA_VERSION}")
  for section, ours in (("sim", cfg.sim), ("data", cfg.data), ("tasks", cfg.control.tasks)):
    try:  # a file from before a field was added holds its default
      diffs = section_differences(meta.get(section), ours, section)
    except ConfigError:
      diffs = differences(None, as_saved(ours), section)
    if diffs:
      raise TaskError(f"{path}: drawn for a different {section} config (first difference, "
                      f"file vs ours: {diffs[0]}); delete it or pass the config it was made "
                      "with")
  suites = {}
  for name in meta["suites"]:
    missing = [f for f in ARRAYS if f"{name}/{f}" not in arrays]
    if missing:
      raise TaskError(f"{path}: suite {name!r} lacks the arrays {missing}; not a whole task "
                      "file")
    suites[name] = TaskSuite(name=name, **{f: arrays[f"{name}/{f}"] for f in ARRAYS})
    _check_suite(path, suites[name], cfg.sim.n_keypoints)
  return suites


def _check_suite(path: Path, suite: TaskSuite, k: int) -> None:
  """Every array of ``suite`` has its task axis and trailing shape, and is finite."""
  counts = {f: getattr(suite, f).shape[0] if getattr(suite, f).ndim else None for f in ARRAYS}
  if len(set(counts.values())) != 1:
    raise TaskError(f"{path}: suite {suite.name!r}'s arrays disagree on the number of tasks: "
                    f"{counts}")
  b = len(suite.large)
  tails = {"start_ee_pose": (3,), "start_keypoints": (k, 2), "start_wrench": (3,),
           "target_keypoints": (k, 2), "target_wrench": (3,), "target_ee_pose": (3,),
           "large": (), "initial_rmse": ()}
  for f in ARRAYS:
    a = getattr(suite, f)
    if f in tails and a.shape[1:] != tails[f]:
      raise TaskError(f"{path}: {suite.name}/{f} has shape {a.shape}, expected "
                      f"{(b, *tails[f])} for {b} tasks of {k} keypoints")
    if a.dtype != bool and not np.isfinite(a).all():
      bad = non_finite_rows(a)
      raise TaskError(f"{path}: {suite.name}/{f} is not finite in tasks {bad[:5].tolist()}")


def named_or_drawn_suites(env: DLOEnv, cfg: Config, tasks_path: str | Path | None,
                          default_path: str | Path) -> dict[str, TaskSuite]:
  """The suites of a ``--tasks`` file the user named, which must exist (:func:`load_suites`),
  or with none named those at ``default_path`` (WORKDIR/tasks.npz), drawn there once."""
  if tasks_path is not None:
    return load_suites(tasks_path, cfg)
  return open_or_make_suites(env, cfg, default_path)


def open_or_make_suites(env: DLOEnv, cfg: Config, path: str | Path) -> dict[str, TaskSuite]:
  """Loads the suites at ``path``, or draws and saves them there first."""
  path = Path(path)
  if path.exists():
    return load_suites(path, cfg)
  suites = make_suites(env, cfg)
  path.parent.mkdir(parents=True, exist_ok=True)
  save_suites(path, suites, cfg)
  return suites
