"""The on-disk dataset: versioned, chunked, checksummed, resumable.

Layout of a dataset directory::

    manifest.json        format, schema version, dataset id, config, seed, commit,
                         field shapes and one entry (file, first, count, sha256) per chunk
    chunk_00000.npz      arrays of data.chunk_trajectories trajectories
    chunk_00001.npz      ...

Per trajectory (T = data.n_steps control steps, K = sim.n_keypoints):

    keypoints (T+1, K, 2)  wrench (T+1, 3) [Fx, Fy, Mz]  ee_pose (T+1, 3) [x, y, theta]
    actions (T, 3)  the clipped velocities actually applied, state t -> t+1
    ee_clipped (T,)  the command was projected back onto the workspace
    stiffness (), damping ()  the rod's per-hinge bending stiffness and joint damping
    reset_bend ()  the initial arc's turning angle
    unstable ()  the simulation became unstable (such trajectories are left out of splits)

Every file is written to a temporary name and renamed, and the manifest is rewritten
after each chunk, so an interrupted collection loses at most the chunk in flight and
resumes from the next one. Loading checks the schema version, every chunk's SHA-256
and every array's shape, and raises :class:`DatasetError` naming what is wrong.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, Optional

import numpy as np

from dlom_jax import config as config_lib
from dlom_jax.utils import atomic_file, atomic_write_text, git_commit, utc_now

FORMAT = "dlom_jax.dataset"
SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
SPLITS = ("train", "val", "test")


class DatasetError(ValueError):
  """A missing, corrupt, truncated or mismatched dataset file."""


KINDS = ("trajectories", "equilibria")


def field_specs(cfg: config_lib.Config, kind: str = "trajectories"
                ) -> dict[str, tuple[tuple[int, ...], str]]:
  """Per-item shape and dtype of every stored array of a dataset of ``kind``: a trajectory
  of the random-destination policy, or one settled state (dlom_jax.data.equilibria)."""
  t, k = cfg.data.n_steps, cfg.sim.n_keypoints
  if kind == "equilibria":
    return {
        "keypoints": ((k, 2), "float32"),
        "wrench": ((3,), "float32"),
        "ee_pose": ((3,), "float32"),
        "qpos": ((cfg.sim.n_capsules,), "float32"),
        "start_bend": ((), "float32"),
        "partner": ((), "int32"),
        "settled": ((), "bool"),
        "unstable": ((), "bool"),
    }
  if kind != "trajectories":
    raise DatasetError(f"dataset kind {kind!r}: choose one of {KINDS}")
  return {
      "keypoints": ((t + 1, k, 2), "float32"),
      "wrench": ((t + 1, 3), "float32"),
      "ee_pose": ((t + 1, 3), "float32"),
      "actions": ((t, 3), "float32"),
      "ee_clipped": ((t,), "bool"),
      "stiffness": ((), "float32"),
      "damping": ((), "float32"),
      "reset_bend": ((), "float32"),
      "unstable": ((), "bool"),
  }


def dataset_id(cfg: config_lib.Config, kind: str = "trajectories") -> str:
  """Hash of everything that determines the data: the sim and data sections and the seed
  (and, for equilibria, the equilibria section).

  The split fractions and seeds are left out: they choose among the items at load time
  and do not change what is stored.
  """
  data = config_lib.to_dict(cfg.data)
  data.pop("split"), data.pop("split_seed")
  key = {"sim": config_lib.to_dict(cfg.sim), "data": data, "seed": cfg.seed,
         "schema_version": SCHEMA_VERSION}
  if kind != "trajectories":
    eq = config_lib.to_dict(cfg.equilibria)
    eq.pop("split"), eq.pop("split_seed")
    key.update(kind=kind, equilibria=eq)
  return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def _count(cfg: config_lib.Config, kind: str) -> int:
  return cfg.equilibria.n_equilibria if kind == "equilibria" else cfg.data.n_trajectories


def _sha256(path: Path) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for block in iter(lambda: f.read(1 << 20), b""):
      h.update(block)
  return h.hexdigest()


def _chunk_name(index: int) -> str:
  return f"chunk_{index:05d}.npz"


def _read_manifest(path: Path) -> dict:
  file = path / MANIFEST
  if not file.exists():
    raise DatasetError(f"{path}: no {MANIFEST}; not a dataset directory, or its collection "
                       "never finished a chunk")
  try:
    manifest = json.loads(file.read_text())
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise DatasetError(f"{file}: corrupt manifest ({e})") from None
  if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
    raise DatasetError(f"{file}: not a {FORMAT} manifest (format="
                       f"{manifest.get('format') if isinstance(manifest, dict) else None!r})")
  version = manifest.get("schema_version")
  if version != SCHEMA_VERSION:
    raise DatasetError(
        f"{file}: schema version {version!r}, but this dlom_jax reads version "
        f"{SCHEMA_VERSION}; recollect it with python -m experiments.collect_data")
  missing = [k for k in _MANIFEST_KEYS if k not in manifest]
  if missing:
    raise DatasetError(f"{file}: corrupt manifest, no {', '.join(missing)}")
  for i, chunk in enumerate(manifest["chunks"]):
    lacks = [k for k in _CHUNK_KEYS if not isinstance(chunk, dict) or k not in chunk]
    if lacks:
      raise DatasetError(f"{file}: corrupt manifest, chunk entry {i} has no {', '.join(lacks)}")
  return manifest


# What a manifest and each of its chunk entries hold (DatasetWriter writes them all).
_MANIFEST_KEYS = ("dataset_id", "config", "fields", "chunks", "complete")
_CHUNK_KEYS = ("file", "index", "first", "count", "sha256", "bytes")


class DatasetWriter:
  """Writes chunks of one dataset; resumes a partial dataset of the same id."""

  def __init__(self, path: str | Path, cfg: config_lib.Config, kind: str = "trajectories"):
    self.path = Path(path)
    self.cfg = cfg
    self.kind = kind
    self.specs = field_specs(cfg, kind)
    self.id = dataset_id(cfg, kind)
    self.path.mkdir(parents=True, exist_ok=True)
    if (self.path / MANIFEST).exists():
      manifest = _read_manifest(self.path)
      if manifest.get("dataset_id") != self.id:
        raise DatasetError(
            f"{self.path} holds dataset {manifest.get('dataset_id')!r} of another config or "
            f"seed (this run's id is {self.id!r}); choose another path or delete it")
      for chunk in manifest["chunks"]:
        _verify_chunk(self.path, chunk)
      self.manifest = manifest
    else:
      self.manifest = {
          "format": FORMAT, "schema_version": SCHEMA_VERSION, "dataset_id": self.id,
          "created": utc_now(), "commit": git_commit(), "seed": cfg.seed,
          "config": config_lib.to_dict(cfg), "kind": kind,
          "n_trajectories": _count(cfg, kind),
          "n_steps": cfg.data.n_steps if kind == "trajectories" else 0,
          "fields": {k: {"shape": list(s), "dtype": d} for k, (s, d) in self.specs.items()},
          "chunks": [], "complete": False,
      }

  @property
  def complete(self) -> bool:
    return bool(self.manifest["complete"])

  @property
  def chunks_done(self) -> int:
    return len(self.manifest["chunks"])

  def write_chunk(self, index: int, first: int, arrays: dict[str, np.ndarray]) -> None:
    """Writes trajectories [first, first + count) atomically, then the manifest."""
    if index != self.chunks_done:
      raise DatasetError(f"chunk {index} written out of order (expected {self.chunks_done})")
    written = sum(c["count"] for c in self.manifest["chunks"])
    if first != written:
      raise DatasetError(f"chunk {index} starts at item {first}, but {written} are written: "
                         "the chunks must follow on without gaps or overlaps")
    count = None
    for name, (shape, dtype) in self.specs.items():
      a = arrays[name]
      count = a.shape[0] if count is None else count
      if a.shape != (count,) + shape or a.dtype != np.dtype(dtype):
        raise DatasetError(f"chunk {index}: {name} has shape {a.shape} dtype {a.dtype}, "
                           f"expected {(count,) + shape} {dtype}")
    file = self.path / _chunk_name(index)
    with atomic_file(file, "wb") as f:
      np.savez(f, dataset_id=np.array(self.id), chunk_index=np.array(index),
               **{k: arrays[k] for k in self.specs})
    self.manifest["chunks"].append({"file": file.name, "index": index, "first": first,
                                    "count": int(count), "sha256": _sha256(file),
                                    "bytes": file.stat().st_size})
    self._write_manifest()

  def finalize(self, extra: Optional[dict] = None) -> None:
    total = sum(c["count"] for c in self.manifest["chunks"])
    if total != _count(self.cfg, self.kind):
      raise DatasetError(f"{self.path}: {total} items written, expected "
                         f"{_count(self.cfg, self.kind)}")
    self.manifest["complete"] = True
    if extra:
      self.manifest.update(extra)
    self._write_manifest()

  def _write_manifest(self) -> None:
    atomic_write_text(self.path / MANIFEST, json.dumps(self.manifest, indent=1) + "\n")


def _verify_chunk(path: Path, chunk: dict) -> None:
  file = path / chunk["file"]
  if not file.exists():
    raise DatasetError(f"{file}: missing (listed in {MANIFEST})")
  size = file.stat().st_size
  if size != chunk["bytes"]:
    raise DatasetError(f"{file}: {size} bytes, the manifest says {chunk['bytes']} "
                       "(truncated or overwritten)")
  digest = _sha256(file)
  if digest != chunk["sha256"]:
    raise DatasetError(f"{file}: SHA-256 {digest[:12]}... does not match the manifest's "
                       f"{chunk['sha256'][:12]}... (the file is corrupt or was modified)")


@dataclasses.dataclass(frozen=True)
class FieldStats:
  """Per-feature mean and standard deviation of one field (over trajectories and time)."""

  mean: np.ndarray
  std: np.ndarray

  def normalize(self, x):
    return (x - self.mean) / self.std

  def denormalize(self, x):
    return x * self.std + self.mean

  def to_dict(self) -> dict:
    return {"mean": self.mean.tolist(), "std": self.std.tolist()}

  @classmethod
  def from_dict(cls, d: dict) -> "FieldStats":
    """Stats as :meth:`to_dict` wrote them; a ValueError names a mean or std that no
    training split gives (misshapen, non-finite, or a std <= 0 that normalising divides by)."""
    mean, std = np.asarray(d["mean"], np.float32), np.asarray(d["std"], np.float32)
    if mean.shape != std.shape or not (np.isfinite(mean).all() and np.isfinite(std).all()
                                       and (std > 0).all()):
      raise ValueError(f"stats mean {mean.tolist()}, std {std.tolist()}: need two finite "
                       "arrays of one shape, the std > 0")
    return cls(mean, std)


@dataclasses.dataclass(frozen=True)
class Dataset:
  """A loaded dataset: its manifest and the arrays of all trajectories (see module doc)."""

  path: Path
  manifest: dict
  arrays: dict[str, np.ndarray]

  @property
  def config(self) -> config_lib.Config:
    return config_lib.from_dict(config_lib.Config, self.manifest["config"])

  @property
  def kind(self) -> str:
    """``trajectories`` or ``equilibria`` (see :func:`field_specs`)."""
    return self.manifest.get("kind", "trajectories")

  @property
  def n_trajectories(self) -> int:
    """The number of items: trajectories, or equilibria for that kind."""
    return int(self.arrays["keypoints"].shape[0])

  @property
  def n_steps(self) -> int:
    """Control steps per trajectory (T)."""
    if "actions" not in self.arrays:
      raise DatasetError(f"{self.path}: a dataset of {self.kind!r}, whose items "
                         "are single states: it has no control steps")
    return int(self.arrays["actions"].shape[1])

  def __getitem__(self, name: str) -> np.ndarray:
    return self.arrays[name]

  def valid_trajectories(self) -> np.ndarray:
    """Indices of the items that stayed stable (and, for equilibria, settled); raises
    DatasetError if there is none, as nothing could be learned or measured from it."""
    ok = ~self.arrays["unstable"]
    if "settled" in self.arrays:
      ok = ok & self.arrays["settled"]
    if not ok.any():
      what = "stayed stable" + (" and settled" if "settled" in self.arrays else "")
      raise DatasetError(
          f"none of the {len(ok)} items of {self.path} {what}: the simulator went unstable "
          f"in {int(self.arrays['unstable'].sum())} of them (a stiffer or less damped rod "
          "than sim.timestep can integrate?)")
    return np.nonzero(ok)[0]

  def splits(self, fractions: Optional[tuple[float, float, float]] = None,
             seed: Optional[int] = None) -> dict[str, np.ndarray]:
    """Disjoint, sorted item indices {"train", "val", "test"} of the valid ones.

    Defaults to the collection config's ``data.split`` and ``data.split_seed`` (for
    equilibria, ``equilibria.split`` and ``equilibria.split_seed``).
    """
    cfg = self.config.equilibria if self.kind == "equilibria" else self.config.data
    fractions = cfg.split if fractions is None else fractions
    seed = cfg.split_seed if seed is None else seed
    return split_indices(self.valid_trajectories(), fractions, seed)

  def stats(self, indices: np.ndarray) -> dict[str, FieldStats]:
    """Normalisation statistics of keypoints, wrench, ee_pose and actions over ``indices``.

    Compute them on the training split only. A feature that never varies (the clamped
    keypoint) gets std 1, so that normalising it gives zeros rather than NaNs.
    """
    if len(indices) == 0:
      raise DatasetError("stats of an empty set of trajectories")
    out = {}
    for name in ("keypoints", "wrench", "ee_pose", "actions"):
      if name not in self.arrays:  # equilibria have no actions
        continue
      x = self.arrays[name][indices].astype(np.float64)
      if self.kind == "trajectories":  # over trajectories and time
        x = x.reshape((-1,) + x.shape[2:])
      std = x.std(axis=0)
      std = np.where(std < 1e-9, 1.0, std)
      out[name] = FieldStats(x.mean(axis=0).astype(np.float32), std.astype(np.float32))
    return out

  def windows(self, indices: np.ndarray, history: int, horizon: int) -> np.ndarray:
    """(N, 2) int32 [trajectory, first state] of every window inside those trajectories.

    A window is ``history`` states up to and including the current one and ``horizon``
    states after it, with the ``history + horizon - 1`` actions between them. Windows
    never cross a trajectory's boundary.
    """
    return window_index(indices, self.n_steps, history, horizon)

  def gather(self, windows: np.ndarray, history: int, horizon: int) -> dict[str, np.ndarray]:
    """Arrays of the windows: keypoints (N, H+K, n_keypoints, 2), wrench and ee_pose
    (N, H+K, 3), actions (N, H+K-1, 3), stiffness and damping (N,)."""
    return gather_windows(self.arrays, windows, history, horizon)


def split_indices(indices: np.ndarray, fractions, seed: int) -> dict[str, np.ndarray]:
  """Shuffles ``indices`` with ``seed`` and cuts them by ``fractions`` (train, val, test)."""
  f = np.asarray(fractions, dtype=np.float64)
  if f.shape != (3,) or not np.all(np.isfinite(f)) or np.any(f < 0) or abs(f.sum() - 1) > 1e-6:
    raise ValueError(f"fractions={tuple(fractions)!r}: need three non-negative fractions "
                     "(train, val, test) that sum to 1")
  indices = np.asarray(indices)
  perm = np.random.default_rng(seed).permutation(indices)
  n = len(perm)
  n_train = int(round(fractions[0] * n))
  n_val = int(round(fractions[1] * n))
  parts = (perm[:n_train], perm[n_train:n_train + n_val], perm[n_train + n_val:])
  return {name: np.sort(p) for name, p in zip(SPLITS, parts)}


def window_index(indices: np.ndarray, n_steps: int, history: int, horizon: int) -> np.ndarray:
  """See :meth:`Dataset.windows`."""
  if history < 1 or horizon < 0:
    raise ValueError(f"history={history}, horizon={horizon}: need history >= 1, horizon >= 0")
  span = history + horizon
  if span > n_steps + 1:
    raise ValueError(f"history + horizon = {span} states exceed a trajectory's {n_steps + 1}")
  starts = np.arange(n_steps + 2 - span)
  traj = np.repeat(np.asarray(indices), len(starts))
  return np.stack([traj, np.tile(starts, len(indices))], axis=1).astype(np.int32)


def gather_windows(arrays: dict[str, Any], windows, history: int, horizon: int) -> dict:
  """Gathers windows from numpy or JAX arrays (works under ``jit`` for JAX arrays)."""
  span = history + horizon
  traj, start = windows[:, 0], windows[:, 1]
  t_states = start[:, None] + np.arange(span)[None]
  t_actions = start[:, None] + np.arange(span - 1)[None]
  out = {name: arrays[name][traj[:, None], t_states] for name in ("keypoints", "wrench",
                                                                    "ee_pose")}
  out["actions"] = arrays["actions"][traj[:, None], t_actions]
  out["stiffness"] = arrays["stiffness"][traj]
  out["damping"] = arrays["damping"][traj]
  return out


def load_dataset(path: str | Path) -> Dataset:
  """Loads and verifies a complete dataset; raises DatasetError naming the problem."""
  path = Path(path)
  manifest = _read_manifest(path)
  if not manifest.get("complete"):
    raise DatasetError(
        f"{path}: incomplete ({len(manifest['chunks'])} chunk(s) written); rerun the same "
        "collection command to resume it")
  cfg = config_lib.from_dict(config_lib.Config, manifest["config"])
  specs = field_specs(cfg, manifest.get("kind", "trajectories"))
  stored = {k: (tuple(v["shape"]), v["dtype"]) for k, v in manifest["fields"].items()}
  if stored != specs:
    raise DatasetError(f"{path}: field shapes {stored} do not match its config's {specs}")
  parts: dict[str, list[np.ndarray]] = {k: [] for k in specs}
  expected_first = 0
  for chunk in manifest["chunks"]:
    _verify_chunk(path, chunk)
    if chunk["first"] != expected_first:
      raise DatasetError(f"{path / chunk['file']}: starts at trajectory {chunk['first']}, "
                         f"expected {expected_first}")
    with np.load(path / chunk["file"]) as z:
      if str(z["dataset_id"]) != manifest["dataset_id"]:
        raise DatasetError(f"{path / chunk['file']}: belongs to dataset {str(z['dataset_id'])!r},"
                           f" not {manifest['dataset_id']!r}")
      for name, (shape, dtype) in specs.items():
        if name not in z.files:
          raise DatasetError(f"{path / chunk['file']}: no array {name!r}")
        a = z[name]
        if a.shape != (chunk["count"],) + shape or a.dtype != np.dtype(dtype):
          raise DatasetError(f"{path / chunk['file']}: {name} has shape {a.shape} dtype "
                             f"{a.dtype}, expected {(chunk['count'],) + shape} {dtype}")
        parts[name].append(a)
    expected_first += chunk["count"]
  if expected_first != manifest["n_trajectories"]:
    raise DatasetError(f"{path}: chunks hold {expected_first} trajectories, the manifest "
                       f"says {manifest['n_trajectories']}")
  arrays = {k: np.concatenate(v) for k, v in parts.items()}
  return Dataset(path=path, manifest=manifest, arrays=arrays)
