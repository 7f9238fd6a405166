"""Batched data collection: one jitted program per chunk, streamed to disk.

``trajectory_program`` simulates a batch of trajectories of the random-destination
policy (``lax.scan`` over control steps, the step vmapped over trajectories);
``collection_program`` jits it with the batch sharded over every local device
through a ``jax.sharding`` mesh. ``collect`` runs the chunks one after the other, writing each
to the dataset while the device simulates the next, so memory stays bounded by two chunks
however large the dataset.

Trajectory i's randomness comes from ``fold_in(PRNGKey(seed), i)`` alone, so the data
do not depend on where a resumed collection picked up, nor (up to float32 round-off
from other batch shapes) on the chunk size or the number of devices.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from dlom_jax import config as config_lib
from dlom_jax.config import Config
from dlom_jax.data.dataset import DatasetWriter, field_specs
from dlom_jax.data.policy import RandomDestinationPolicy
from dlom_jax.sim import DLOEnv
from dlom_jax.utils import differences

TRAJ_AXIS = "traj"


def trajectory_keys(seed: int, first: int, count: int) -> jax.Array:
  """(count, 2) uint32 PRNG keys of trajectories [first, first + count)."""
  base = jax.random.PRNGKey(seed)
  return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(first, first + count))


def _log_uniform(key, lo_hi: Sequence[float]) -> jax.Array:
  lo, hi = math.log(lo_hi[0]), math.log(lo_hi[1])
  return jnp.exp(jax.random.uniform(key, (), minval=lo, maxval=hi))


def trajectory_program(env: DLOEnv, cfg: Config) -> Callable[[jax.Array], dict]:
  """``keys (B, 2) -> dict`` of B trajectories' arrays (see ``dlom_jax.data.dataset``).

  The scan over control steps is outermost and the step inside it is vmapped over
  the batch, rather than a vmapped per-trajectory scan: vmapping a scan whose initial
  carry is only partly batched (most of a fresh ``mjx.Data`` is) makes JAX batch the
  whole MJX step several times over to find the carry's batching, which took
  seconds per pass for the 40-capsule rod.
  """
  data_cfg = cfg.data
  policy = RandomDestinationPolicy(env, data_cfg)
  randomise = data_cfg.stiffness_scale != (1.0, 1.0) or data_cfg.damping_scale != (1.0, 1.0)
  k_nominal, c_nominal = env.cfg.bending_stiffness, env.cfg.joint_damping

  def rod(props):
    # Without randomisation the model stays a compile-time constant.
    if randomise:
      return env.with_params(props["stiffness"], props["damping"])
    return env.model

  def init(key):
    k_bend, k_sign, k_stiff, k_damp, k_policy, k_steps = jax.random.split(key, 6)
    bend = jax.random.uniform(k_bend, (), minval=data_cfg.reset_bend_min,
                              maxval=data_cfg.reset_bend_max)
    bend = jnp.where(jax.random.bernoulli(k_sign), bend, -bend)
    props = {"stiffness": (k_nominal * _log_uniform(k_stiff, data_cfg.stiffness_scale)
                           ).astype(jnp.float32),
             "damping": (c_nominal * _log_uniform(k_damp, data_cfg.damping_scale)
                         ).astype(jnp.float32),
             "reset_bend": bend}
    state = env.reset(rod(props), bend, forward=False)
    return (state, policy.init(k_policy), k_steps), props

  def step(carry, props):
    state, pstate, key = carry
    key, k_act = jax.random.split(key)
    u, pstate = policy(pstate, state, k_act)
    state = env.step(state, u, rod(props))
    return (state, pstate, key), (state.keypoints, state.wrench, state.ee_pose,
                                  state.applied_u, state.ee_clipped)

  def program(keys):
    carry, props = jax.vmap(init)(keys)
    s0 = carry[0]
    carry, (kp, wr, pose, act, clipped) = jax.lax.scan(
        lambda c, _: jax.vmap(step)(c, props), carry, None, length=data_cfg.n_steps)
    batch_first = lambda x: jnp.swapaxes(x, 0, 1)
    first = lambda x0, xs: jnp.concatenate([x0[:, None], batch_first(xs)], axis=1)
    return {
        "keypoints": first(s0.keypoints, kp), "wrench": first(s0.wrench, wr),
        "ee_pose": first(s0.ee_pose, pose), "actions": batch_first(act),
        "ee_clipped": batch_first(clipped), "unstable": carry[0].unstable, **props,
    }

  return program


def trajectory_mesh(devices: Optional[Sequence[jax.Device]] = None) -> Mesh:
  """A 1-D mesh over ``devices`` (default: all local devices) along the trajectory axis."""
  devices = jax.local_devices() if devices is None else list(devices)
  return Mesh(np.asarray(devices), (TRAJ_AXIS,))


def collection_program(env: DLOEnv, cfg: Config, mesh: Mesh):
  """``jit(trajectory_program)`` with keys and outputs sharded over ``mesh``."""
  sharding = NamedSharding(mesh, PartitionSpec(TRAJ_AXIS))
  return jax.jit(trajectory_program(env, cfg), in_shardings=sharding, out_shardings=sharding)


def chunk_size(cfg: Config, n_devices: int) -> int:
  """Trajectories per compiled call: data.chunk_trajectories, at most the dataset, rounded
  up to a multiple of the device count."""
  size = min(cfg.data.chunk_trajectories, cfg.data.n_trajectories)
  return -(-size // n_devices) * n_devices


@dataclasses.dataclass
class CollectStats:
  """Wall-clock seconds of one ``collect`` call; compile is separate from the rest."""

  build_s: float = 0.0  # model construction and tracing
  compile_s: float = 0.0  # XLA compile of the chunk program (or its cache load)
  simulate_write_s: float = 0.0  # all chunks: simulation overlapped with writing
  write_s: float = 0.0  # host time spent converting and writing chunks
  total_s: float = 0.0
  chunks_written: int = 0
  chunks_resumed: int = 0
  chunk_trajectories: int = 0
  n_devices: int = 1
  chunk_done_s: list = dataclasses.field(default_factory=list)  # since the loop started


def collect(cfg: Config, path: str | Path, *, devices: Optional[Sequence[jax.Device]] = None,
            progress: bool = True, max_chunks: Optional[int] = None) -> CollectStats:
  """Collects ``cfg.data.n_trajectories`` trajectories into the dataset at ``path``.

  Resumes a partial dataset of the same config and seed from its last complete
  chunk and does nothing for a complete one. ``max_chunks`` stops after that many new
  chunks (the dataset stays incomplete and resumable).
  """
  t_start = time.perf_counter()
  stats = CollectStats()
  writer = DatasetWriter(path, cfg)
  if writer.complete:
    stats.total_s = time.perf_counter() - t_start
    return stats
  mesh = trajectory_mesh(devices)
  n_dev = mesh.devices.size
  size = chunk_size(cfg, n_dev)
  n_total = cfg.data.n_trajectories
  # Chunks on disk follow data.chunk_trajectories, independent of the device count.
  per_file = min(cfg.data.chunk_trajectories, n_total)
  n_chunks = -(-n_total // per_file)
  todo = list(range(writer.chunks_done, n_chunks))
  if max_chunks is not None:
    todo = todo[:max_chunks]
  stats.chunks_resumed = writer.chunks_done
  stats.chunk_trajectories, stats.n_devices = size, n_dev
  if not todo:  # every chunk is on disk: nothing to compile
    if writer.chunks_done == n_chunks:
      writer.finalize()
    stats.total_s = time.perf_counter() - t_start
    return stats

  env = DLOEnv(cfg.sim)
  program = collection_program(env, cfg, mesh)
  sharding = NamedSharding(mesh, PartitionSpec(TRAJ_AXIS))

  def keys_of(chunk: int) -> jax.Array:
    # The last chunk is padded to the compiled size; the padding is simulated and dropped.
    keys = trajectory_keys(cfg.seed, chunk * per_file, size)
    return jax.device_put(keys, sharding)

  t0 = time.perf_counter()
  lowered = program.lower(jax.ShapeDtypeStruct((size, 2), jnp.uint32, sharding=sharding))
  t1 = time.perf_counter()
  compiled = lowered.compile()
  t2 = time.perf_counter()
  stats.build_s, stats.compile_s = t1 - t0, t2 - t1

  specs = field_specs(cfg)

  def write(chunk: int, out: dict) -> None:
    tw = time.perf_counter()
    count = min(per_file, n_total - chunk * per_file)
    host = {k: np.asarray(v[:count]).astype(specs[k][1]) for k, v in out.items()}
    writer.write_chunk(chunk, chunk * per_file, host)
    stats.write_s += time.perf_counter() - tw
    stats.chunks_written += 1
    stats.chunk_done_s.append(time.perf_counter() - t_loop)

  counts = {c: min(per_file, n_total - c * per_file) for c in todo}
  bar = _progress(sum(counts.values()), progress, desc=f"collect {Path(path).name}")
  t_loop = time.perf_counter()
  stream_chunks(todo, lambda c: compiled(keys_of(c)), write, lambda c: bar.update(counts[c]))
  bar.close()
  stats.simulate_write_s = time.perf_counter() - t_loop
  if writer.chunks_done == n_chunks:
    writer.finalize()
  stats.total_s = time.perf_counter() - t_start
  return stats


def stream_chunks(chunks, run: Callable, write: Callable, done: Callable = lambda chunk: None):
  """``run(chunk)`` for every chunk, writing each one's output (``write(chunk, out)``, then
  ``done(chunk)``) while the device already runs the next: JAX dispatches asynchronously, so
  the host's conversion and disk writes overlap the simulation."""
  pending = None
  for chunk in chunks:
    out = run(chunk)
    if pending is not None:
      write(*pending)
      done(pending[0])
    pending = (chunk, out)
  if pending is not None:
    jax.block_until_ready(pending[1])
    write(*pending)
    done(pending[0])


def _progress(total: int, enabled: bool, desc: str):
  from tqdm.auto import tqdm

  return tqdm(total=total, disable=not enabled, desc=desc, unit="traj", dynamic_ncols=True)


def open_dataset(cfg: Config, path: str | Path, *, collect_missing: bool = False,
                 progress: bool = True):
  """Loads the dataset of ``cfg`` at ``path``.

  With ``collect_missing`` a dataset that is not there yet (or only partly) is collected
  (or resumed) there first; without it a path that holds no dataset raises DatasetError,
  so a mistyped ``--dataset`` is not silently filled with new data. Raises DatasetError
  too if the dataset there was collected with another sim/data config or seed, so a
  model is never trained on data it does not describe.
  """
  from dlom_jax.data.dataset import MANIFEST, DatasetError, dataset_id, load_dataset

  path = Path(path)
  if collect_missing:
    collect(cfg, path, progress=progress)  # returns at once for a complete dataset
  elif not (path / MANIFEST).exists():
    raise DatasetError(f"{path}: no dataset there ({MANIFEST} missing); collect it with "
                       f"python -m experiments.collect_data --preset {cfg.name} --dataset {path}, "
                       "or leave the path out to collect into the work directory")
  ds = load_dataset(path)
  if ds.manifest["dataset_id"] != dataset_id(cfg):
    raise DatasetError(f"{path} was collected with another sim/data config or seed than this "
                       f"run's ({_first_difference(ds.manifest.get('config', {}), cfg)}); pass "
                       "the matching --preset and overrides, or another path")
  return ds


def _first_difference(stored: dict, cfg: config_lib.Config) -> str:
  """The first field of sim, data or seed where a dataset's stored config and ``cfg``
  differ (the split is left out, as the dataset id leaves it)."""
  def key(c: dict) -> dict:
    data = {k: v for k, v in c.get("data", {}).items() if k not in ("split", "split_seed")}
    return {"seed": c.get("seed"), "sim": c.get("sim"), "data": data}
  ours = config_lib.as_saved(cfg)
  diffs = differences(key(stored), key(ours))
  return diffs[0] if diffs else "the schema version"
