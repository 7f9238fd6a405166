"""Perturbations of the closed loop: realistic sensing and a plant rod unlike the training rod.

The controller of :func:`dlom_jax.control.closed_loop.episode_segment` measures the plant
through :func:`measure` and its commands reach the plant through :func:`delay_command`:

* keypoint noise: Gaussian, ``keypoint_sigma`` (m) on each coordinate;
* keypoint dropout: each keypoint is missing with probability ``dropout``, independently
  per keypoint and control step;
* occlusion: the contiguous run of ``occlusion_length`` keypoints from index
  ``occlusion_start`` is missing from every measurement of the episode;
* wrench noise and bias: Gaussian, ``wrench_sigma`` (3,), plus a constant ``wrench_bias``
  (3,) on the measured clamp wrench [Fx, Fy, Mz] (N, N, N m), the one the tension guard
  and the force-space planner read;
* actuation delay: a command is executed ``delay`` control steps (0 .. :data:`MAX_DELAY`)
  after it was computed; before the first command arrives the gripper holds still;
* the test rod: the plant's bending stiffness and joint damping are ``stiffness_scale`` and
  ``damping_scale`` times the training rod's (:func:`rod_model`), while the controller's
  learned models are left as they are.

A missing keypoint is filled by ``estimate`` (:func:`fill_missing`): by default it holds
its last measured value (noise included), so the controller sees a stale keypoint, not a
gap, and its model and switching test read it as measured; ``interpolate`` uses the visible
keypoints alone; ``force`` takes the rod's static shape at the measured wrench and moves
it to agree with the visible keypoints (shape from force and partial vision); ``f2pt``
does the same with the learned F2PT's shape at that wrench, a map trained on moving rods,
whose wrench carries the viscous part that the static shape lacks. The episode
starts from one full view of the rod at rest (noise applies, dropout and occlusion do
not), so every keypoint has a value to hold from the start. The gripper's pose and applied
velocity are the robot's own, and stay exact.

Every level is traced (:class:`Perturbation`), so a vmap over levels sweeps them in one
program, like the settings of :class:`dlom_jax.control.closed_loop.Hyper`. The random draws
come from a key carried in the loop (:class:`PerturbState`), made from the level's
``seed`` and the task's index (:func:`episode_key`): rows with the same seed see the same
draws (common random numbers), and a run is reproducible from its seed. A level that is
off passes the true value through unchanged, bit for bit.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dlom_jax.config import PerturbConfig
from dlom_jax.config.schema import ESTIMATES
from dlom_jax.config.schema import MAX_DELAY  # control steps: the pending commands' queue
from dlom_jax.utils import concrete


@struct.dataclass
class Perturbation:
  """Traced perturbation levels of one closed loop, SI units (each field may carry a
  leading axis for vmap; :func:`stack_perturbations` builds them from configs)."""

  keypoint_sigma: jax.Array  # () m, per coordinate
  dropout: jax.Array  # () probability that a keypoint is missing from one measurement
  occlusion_start: jax.Array  # () int32, the first occluded keypoint
  occlusion_length: jax.Array  # () int32, occluded keypoints (0: none)
  wrench_sigma: jax.Array  # (3,) N, N, N m
  wrench_bias: jax.Array  # (3,) N, N, N m
  delay: jax.Array  # () int32 in 0..MAX_DELAY, control steps
  stiffness_scale: jax.Array  # () the plant rod's bending stiffness / the training rod's
  damping_scale: jax.Array  # () its joint damping / the training rod's
  seed: jax.Array  # () int32, of the random draws
  estimate: jax.Array | int = 0  # () int32, index into ESTIMATES: how missing keypoints are filled
  # The estimates :func:`measure` computes (static): those of the rows that can miss a
  # keypoint. Every estimate is computed and the traced ``estimate`` picks one, so a fill no
  # row uses (a shape map's solve, the F2PT's forward pass) would cost every step for nothing.
  estimates: tuple[str, ...] = struct.field(pytree_node=False, default=ESTIMATES)


@struct.dataclass
class PerturbState:
  """The perturbations' part of the loop's carry (every field may be batched)."""

  levels: Perturbation
  key: jax.Array  # (2,) uint32, the next draws' key
  seen: jax.Array  # (K, 2) each keypoint's last measured position, held while it is missing
  pending: jax.Array  # (MAX_DELAY, 3) commands computed but not yet executed, oldest first


def perturbation(row: PerturbConfig, n_keypoints: int) -> Perturbation:
  """The traced levels of one config row (no leading axis); see :func:`stack_perturbations`."""
  return jax.tree_util.tree_map(lambda x: x[0], _stack([row], n_keypoints, ["perturbation"]))


def stack_perturbations(rows: Sequence[PerturbConfig], n_keypoints: int) -> Perturbation:
  """The rows (e.g. one per setting of :func:`dlom_jax.control.episodes_program`) as one
  :class:`Perturbation` with a leading axis (S,), in SI units (the keypoint noise's mm
  become m). Each row is validated against the rod's ``n_keypoints``; a bad one raises
  ConfigError naming its index, field and value, e.g. ``perturbations[2].delay=3``."""
  rows = list(rows)
  return _stack(rows, n_keypoints, [f"perturbations[{i}]" for i in range(len(rows))])


def _stack(rows: list, n_keypoints: int, wheres: list[str]) -> Perturbation:
  if not rows:
    raise ValueError("stack_perturbations: need at least one row")
  for row, where in zip(rows, wheres):
    if not isinstance(row, PerturbConfig):
      raise TypeError(f"{where} is a {type(row).__name__}: pass a config.PerturbConfig")
    row.validate(n_keypoints, where=where)
  col = lambda name, dtype, unit=1: jnp.asarray(
      np.asarray([getattr(r, name) for r in rows], np.float64) * unit, dtype)
  return Perturbation(
      keypoint_sigma=col("keypoint_sigma_mm", jnp.float32, 1e-3),
      dropout=col("dropout", jnp.float32),
      occlusion_start=col("occlusion_start", jnp.int32),
      occlusion_length=col("occlusion_length", jnp.int32),
      wrench_sigma=col("wrench_sigma", jnp.float32),
      wrench_bias=col("wrench_bias", jnp.float32),
      delay=col("delay", jnp.int32),
      stiffness_scale=col("stiffness_scale", jnp.float32),
      damping_scale=col("damping_scale", jnp.float32),
      seed=col("seed", jnp.int32),
      estimate=jnp.asarray([ESTIMATES.index(r.estimate) for r in rows], jnp.int32),
      estimates=tuple(e for e in ESTIMATES
                      if any(r.estimate == e and _can_miss(r.occlusion_length, r.dropout)
                             for r in rows)))


def _can_miss(occlusion_length, dropout) -> np.ndarray:
  """Whether levels with this occlusion and dropout (scalars or arrays) can miss a
  keypoint, which is when their estimate is used."""
  return (np.asarray(occlusion_length) > 0) | (np.asarray(dropout) > 0)


def episode_key(seed: jax.Array | int, task: jax.Array | int = 0) -> jax.Array:
  """The key of one episode's draws (2,) uint32: the seed's, folded with the task's index,
  so the tasks of a batch draw independently and a single task (index 0) draws as the
  first of a batch."""
  return jax.random.fold_in(jax.random.PRNGKey(seed), task)


def occluded(levels: Perturbation, n_keypoints: int) -> jax.Array:
  """(K,) bool: the keypoints hidden by the occlusion, a contiguous run."""
  index = jnp.arange(n_keypoints)
  return (index >= levels.occlusion_start) & (index < levels.occlusion_start
                                              + levels.occlusion_length)


def fill_missing(measured: jax.Array, missing: jax.Array,
                 reference: jax.Array | None = None) -> jax.Array:
  """``measured`` (K, 2) with its ``missing`` (K,) keypoints estimated from the visible ones.

  The residual ``measured - reference`` of the visible keypoints is interpolated linearly
  along the rod between the nearest visible neighbours (the nearest one's is held past
  either end) and added to ``reference`` (K, 2) at the missing ones. Without a reference
  this interpolates the keypoints themselves (vision alone); with the static shape at the
  measured wrench it is shape from force, corrected by what the camera still sees. With
  no keypoint visible the reference itself is the estimate.
  """
  k = measured.shape[-2]
  reference = jnp.zeros_like(measured) if reference is None else reference
  residual = measured - reference
  index = jnp.arange(k)
  visible = ~missing
  left = jax.lax.cummax(jnp.where(visible, index, -1))
  right = jax.lax.cummin(jnp.where(visible, index, k), reverse=True)
  has_left, has_right = left >= 0, right < k
  lo, hi = jnp.clip(left, 0, k - 1), jnp.clip(right, 0, k - 1)
  weight = jnp.where(has_left & has_right, (index - lo) / jnp.maximum(hi - lo, 1),
                     jnp.where(has_right, 1.0, 0.0)).astype(measured.dtype)
  between = (1 - weight)[:, None] * residual[lo] + weight[:, None] * residual[hi]
  between = jnp.where((has_left | has_right)[:, None], between, 0.0)
  return jnp.where(missing[:, None], reference + between, measured)


def measure(levels: Perturbation, key: jax.Array, obs: Any,
            seen: jax.Array | None = None,
            static_shape: Callable[[jax.Array], jax.Array] | None = None,
            learned_shape: Callable[[jax.Array], jax.Array] | None = None
            ) -> tuple[Any, jax.Array]:
  """The controller's measurement of the plant's true observation ``obs``
  (:class:`dlom_jax.control.closed_loop.Observation`, keypoints (K, 2)); returns (measured
  observation, the keypoints the controller sees (K, 2): measured where visible, the
  estimate where missing, which the ``hold`` estimate shows again next time).

  ``seen`` (K, 2) holds what a missing keypoint shows under the ``hold`` estimate; without
  it the rod is seen whole (the episode's first view), with noise only. Only the
  estimates of ``levels.estimates`` are computed.
  ``static_shape(wrench (3,)) -> (K, 2)``, the rod's static map, serves the ``force``
  estimate (:func:`fill_missing`) and ``learned_shape``, the same from a learned F2PT, the
  ``f2pt`` estimate; a plant without them holds instead (see :func:`check_estimate`). A
  level that is off leaves its part of the observation bit for bit as it was.
  """
  k_noise, k_drop, k_wrench = jax.random.split(key, 3)
  wrench = obs.wrench
  sigma = levels.wrench_sigma
  wrench = jnp.where(sigma > 0, wrench + sigma * jax.random.normal(k_wrench, wrench.shape,
                                                                   wrench.dtype), wrench)
  wrench = jnp.where(levels.wrench_bias != 0, wrench + levels.wrench_bias, wrench)
  true = obs.keypoints
  noisy = jnp.where(levels.keypoint_sigma > 0,
                    true + levels.keypoint_sigma * jax.random.normal(k_noise, true.shape,
                                                                     true.dtype), true)
  if seen is None:
    keypoints = noisy
  else:
    n = true.shape[-2]
    missing = occluded(levels, n) | (jax.random.uniform(k_drop, (n,)) < levels.dropout)
    held = jnp.where(missing[:, None], seen, noisy)

    def from_map(shape):
      if shape is None:
        return held
      estimate = shape(wrench)
      if estimate.shape != noisy.shape:  # e.g. an F2PT trained on another keypoint count
        raise ValueError(f"a shape map gave keypoints of shape {tuple(estimate.shape)} for "
                         f"a rod measured as {tuple(noisy.shape)}: its model was trained "
                         "on another keypoint count")
      return fill_missing(noisy, missing, estimate.astype(noisy.dtype))
    # Every estimate in use is computed and one is selected: the choice is traced, so one
    # program sweeps it with the levels. The order is ESTIMATES'. One that is not computed
    # (Perturbation.estimates; check_computed refuses it where the levels are concrete)
    # shows NaN at the missing keypoints, so a row that picks it under a trace fails as a
    # non-finite episode instead of seeing another fill.
    fills = {"interpolate": lambda: fill_missing(noisy, missing),
             "force": lambda: from_map(static_shape),
             "f2pt": lambda: from_map(learned_shape)}
    absent = jnp.where(missing[:, None], jnp.nan, noisy)
    keypoints = jnp.stack([held] + [fills[e]() if e in levels.estimates else absent
                                    for e in ESTIMATES[1:]])[levels.estimate]
  return obs.replace(keypoints=keypoints, wrench=wrench), keypoints


def check_computed(levels: Perturbation) -> None:
  """Refuses, where concrete, a row that can miss a keypoint and names an estimate its
  levels do not compute (:attr:`Perturbation.estimates`): :func:`measure` would show NaN
  in its place."""
  values, length, dropout = (concrete(x) for x in (levels.estimate, levels.occlusion_length,
                                                   levels.dropout))
  if values is None:
    return
  missing = (np.ones(np.shape(values), bool) if length is None or dropout is None
             else _can_miss(length, dropout))
  values, missing = (np.ravel(x) for x in np.broadcast_arrays(values, missing))
  named = {ESTIMATES[v] for v in values[missing]} - {"hold", *levels.estimates}
  if named:
    raise ValueError(f"estimate={sorted(named)[0]!r} is not among the estimates these levels "
                     f"compute (Perturbation.estimates={levels.estimates}); build the levels "
                     "with stack_perturbations")


def check_estimate(levels: Perturbation, has_static_map: bool,
                   has_learned_map: bool = False) -> None:
  """Refuses, where concrete, the ``force`` estimate for a plant that has no static map
  (the learned model as the plant senses no wrench) and the ``f2pt`` estimate for one
  given no learned F2PT."""
  check_computed(levels)
  values = concrete(levels.estimate)
  if values is None:
    return
  if not has_static_map and (values == ESTIMATES.index("force")).any():
    raise ValueError("estimate='force': this plant senses no wrench and has no static map "
                     "to estimate the shape from; use the simulator (SimPlant)")
  if not has_learned_map and (values == ESTIMATES.index("f2pt")).any():
    raise ValueError("estimate='f2pt': this plant was given no learned F2PT to estimate the "
                     "shape from (SimPlant(env, learned_shape=...)), or senses no wrench")


def init_perturb_state(levels: Perturbation, key: jax.Array, obs: Any) -> tuple[PerturbState,
                                                                                   Any]:
  """The carry's perturbation state and the controller's first measurement of ``obs``, a
  full view (see :func:`measure`); nothing is pending yet (the gripper was at rest)."""
  key, sub = jax.random.split(key)
  measured, seen = measure(levels, sub, obs)
  pending = jnp.zeros((MAX_DELAY, 3), obs.keypoints.dtype)
  return PerturbState(levels, key, seen, pending), measured


def delay_command(pending: jax.Array, u: jax.Array, delay: jax.Array
                  ) -> tuple[jax.Array, jax.Array]:
  """The command executed now and the queue after it: (executed (3,), pending
  (MAX_DELAY, 3)).

  ``pending`` holds the last MAX_DELAY commands, oldest first, and ``u`` (3,) is the one just
  computed; ``delay`` (traced, 0..MAX_DELAY) picks which of them is executed: ``u`` itself
  at 0, the one computed ``delay`` steps ago otherwise.
  """
  queue = jnp.concatenate([pending, u[None]])
  executed = jax.lax.dynamic_index_in_dim(queue, MAX_DELAY - delay, keepdims=False)
  return executed, queue[1:]


def rod_model(env: Any, stiffness_scale: jax.Array, damping_scale: jax.Array,
              model: Any = None) -> Any:
  """The MJX model of the test rod: ``env``'s (or ``model``) with the bending stiffness and
  joint damping of every hinge of the rod multiplied by the (scalar, possibly traced)
  scales; the end-effector's joints and everything else stay as they are. Build it inside
  the vmapped function, so that only these two arrays become runtime inputs (see
  :meth:`dlom_jax.sim.DLOEnv.with_params`)."""
  model = env.model if model is None else model
  n = env.cfg.n_capsules
  for name, scale in (("stiffness_scale", stiffness_scale), ("damping_scale", damping_scale)):
    if jnp.ndim(scale) != 0:
      raise ValueError(f"{name} of shape {jnp.shape(scale)}: expected a scalar; vmap over a "
                       "batch of them")
  return model.replace(
      jnt_stiffness=model.jnt_stiffness.at[:n].multiply(stiffness_scale),
      dof_damping=model.dof_damping.at[:n].multiply(damping_scale))


def middle_run_start(n_keypoints: int, length: int) -> int:
  """The first keypoint of a run of ``length`` in the middle of the rod: where the
  robustness run and the fill study hide keypoints."""
  return (n_keypoints - length) // 2


def occlusion_fill_errors(sim: Any, keypoints: Any, wrench: Any, occluded: Any,
                          f2pt: tuple[Any, Any] | None = None, batch: int = 4096) -> dict:
  """How far each estimate of occluded keypoints lies from the truth, on frames of a rod.

  ``sim`` the SimConfig of the rod, ``keypoints`` (N, K, 2) its true keypoints (m),
  ``wrench`` (N, 3) its clamp wrench as sensed, ``occluded`` (K,) bool the keypoints the
  camera misses, ``f2pt`` an optional learned (RepresentationModel, params) wrench ->
  shape map. Returns, per estimate, the per-frame mean distance (mm) over the occluded
  keypoints, (N,): ``interpolate`` (the visible keypoints alone), ``force`` (the exact
  static shape at the wrench, its residual interpolated from the visible keypoints, the
  closed loop's ``force`` estimate), ``static_map`` (that shape alone) and, with
  ``f2pt``, ``f2pt`` and ``f2pt_alone`` likewise with the learned map.
  """
  from dlom_jax.sim import statics

  keypoints = np.asarray(keypoints, np.float32)
  wrench = np.asarray(wrench, np.float32)
  occluded = np.asarray(occluded, bool)
  if keypoints.ndim != 3 or keypoints.shape[-1] != 2 or wrench.shape != (len(keypoints), 3):
    raise ValueError(f"keypoints {keypoints.shape} and wrench {wrench.shape}: need (N, K, 2) "
                     "and (N, 3)")
  if occluded.shape != keypoints.shape[1:2] or not occluded.any() or occluded.all():
    raise ValueError(f"occluded {occluded.astype(int).tolist()}: need one flag per keypoint "
                     f"({keypoints.shape[1]}), some but not all of them set")
  missing = jnp.asarray(occluded)
  fill = jax.jit(jax.vmap(lambda kp, ref: fill_missing(kp, missing, ref)))
  exact = jax.jit(lambda w: statics.keypoints_from_wrench(sim, w))

  def error(estimate, truth):
    d = np.linalg.norm(np.asarray(estimate) - truth, axis=-1)
    return 1e3 * d[:, occluded].mean(axis=-1)

  out: dict[str, list] = {}
  for lo in range(0, len(keypoints), batch):
    truth = keypoints[lo:lo + batch]
    kp, w = jnp.asarray(truth), jnp.asarray(wrench[lo:lo + batch])
    out.setdefault("interpolate", []).append(error(fill(kp, jnp.zeros_like(kp)), truth))
    maps = {"force": ("static_map", exact(w))}  # estimate: (the map alone, its shape)
    if f2pt is not None:
      model, params = f2pt  # an F2PT gives (N, 2K)
      maps["f2pt"] = ("f2pt_alone", jnp.reshape(model.predict(params, w), kp.shape))
    for name, (alone, shape) in maps.items():
      out.setdefault(name, []).append(error(fill(kp, shape), truth))
      out.setdefault(alone, []).append(error(shape, truth))
  return {k: np.concatenate(v) for k, v in out.items()}


def occlusion_fill_study(dataset_path: Any, n_occluded: int = 3, transformers_dir: Any = None,
                         max_frames: int = 20000, seed: int = 0) -> dict:
  """:func:`occlusion_fill_errors` on up to ``max_frames`` frames (drawn with ``seed``) of
  a collected dataset's test split, ``n_occluded`` keypoints hidden in the middle of the
  rod as the robustness run hides them, with the F2PT of ``transformers_dir`` if given.
  The static map is the dataset's preset rod's, whatever rod each trajectory had.

  Returns the median and mean error (mm) of each estimate over all frames and over each
  quartile of the frame's rod speed (the largest keypoint speed between it and the next
  frame): a moving rod's wrench carries a viscous part that the static map does not.
  """
  from dlom_jax.data.dataset import load_dataset
  from dlom_jax.models import representation

  data = load_dataset(dataset_path)
  if data.kind != "trajectories":
    raise ValueError(f"{dataset_path}: a dataset of {data.kind}; the fill is measured on "
                     "moving rods, a dataset of trajectories (experiments.collect_data)")
  cfg = data.config
  k = cfg.sim.n_keypoints
  if max_frames < 1:
    raise ValueError(f"max_frames={max_frames}: measure at least one frame")
  if not 1 <= n_occluded <= k - 2:
    raise ValueError(f"n_occluded={n_occluded}: hide 1 to {k - 2} of the {k} keypoints "
                     "(the clamped one and another stay visible)")
  occluded = np.zeros(k, bool)
  start = middle_run_start(k, n_occluded)
  occluded[start:start + n_occluded] = True
  test = data.splits()["test"]
  kp = data["keypoints"][test]  # (n, T+1, K, 2)
  speed = np.linalg.norm(np.diff(kp, axis=1), axis=-1).max(axis=-1) / cfg.sim.control_dt
  frames = np.stack(np.meshgrid(np.arange(len(test)), np.arange(kp.shape[1] - 1),
                                indexing="ij"), -1).reshape(-1, 2)
  rng = np.random.default_rng(seed)
  if len(frames) > max_frames:
    frames = frames[np.sort(rng.choice(len(frames), max_frames, replace=False))]
  i, t = frames[:, 0], frames[:, 1]
  f2pt = None
  if transformers_dir:
    from dlom_jax.control.benchmark import check_model_rod
    check_model_rod(transformers_dir, cfg.sim)
    f2pt = representation.load_model(Path(transformers_dir) / "f2pt")
  if f2pt is not None and f2pt[0].name != "f2pt":
    raise ValueError(f"{transformers_dir}/f2pt holds a {f2pt[0].name!r} model, not an F2PT")
  if f2pt is not None and int(f2pt[0].y_stats.mean.size) != 2 * k:
    raise ValueError(f"{transformers_dir}/f2pt predicts {f2pt[0].y_stats.mean.size // 2} "
                     f"keypoints; the rod of {dataset_path} has {k} (another preset's model?)")
  errors = occlusion_fill_errors(cfg.sim, kp[i, t], data["wrench"][test][i, t], occluded, f2pt)
  v = speed[i, t]
  edges = np.quantile(v, [0.0, 0.25, 0.5, 0.75, 1.0])
  bins = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, 3)

  def summary(sel):
    return {name: {"median_mm": float(np.median(e[sel])), "mean_mm": float(np.mean(e[sel]))}
            for name, e in errors.items()}

  return {"dataset": str(dataset_path), "n_frames": int(len(frames)),
          "n_trajectories": int(len(test)), "occluded_keypoints": np.nonzero(occluded)[0].tolist(),
          "n_keypoints": k, "stiffness_range": [float(data["stiffness"][test].min()),
                                                 float(data["stiffness"][test].max())],
          "all": summary(np.ones(len(v), bool)),
          "by_speed": [{"speed_m_per_s": [float(edges[b]), float(edges[b + 1])],
                        **summary(bins == b)} for b in range(4)]}
