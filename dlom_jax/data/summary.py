"""Collects the random-destination dataset and summarises it (timing, counts, coverage).

:func:`collect_and_summarise` writes the dataset (resuming an interrupted one),
``collect_<preset>.json`` (wall time with compile separated out, counts, device,
commit, date, coverage statistics), ``coverage_<preset>.png`` and the resolved
``config.json``. ``python -m experiments.collect_data`` is its command line.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax

from dlom_jax import cli, config as config_lib
from dlom_jax.data import coverage
from dlom_jax.data.collect import collect
from dlom_jax.data.dataset import load_dataset
from dlom_jax.utils import provenance, write_json


# The paper preset's target: the whole dataset in under a minute, compile included.
TARGET_TOTAL_S = 60.0


def collect_and_summarise(cfg: config_lib.Config, workdir: str | Path,
                          dataset_path: str | Path | None = None, progress: bool = True) -> dict:
  """Collects (or resumes) the dataset, verifies it by loading it, and writes the summary."""
  workdir = Path(workdir)
  dataset_path = Path(dataset_path) if dataset_path else workdir / "dataset"
  cli.write_config(cfg, workdir)
  stats = collect(cfg, dataset_path, progress=progress)
  t_load = time.perf_counter()
  ds = load_dataset(dataset_path)
  load_s = time.perf_counter() - t_load
  splits = ds.splits(cfg.data.split, cfg.data.split_seed)
  n_unstable = int(ds["unstable"].sum())
  summary = {
      "provenance": provenance(),
      "preset": cfg.name,
      "dataset": {
          "path": str(dataset_path), "id": ds.manifest["dataset_id"],
          "schema_version": ds.manifest["schema_version"],
          "n_trajectories": ds.n_trajectories, "n_steps": ds.n_steps,
          "n_transitions": ds.n_trajectories * ds.n_steps,
          "n_unstable": n_unstable,
          "split_sizes": {k: int(len(v)) for k, v in splits.items()},
          "bytes": sum(c["bytes"] for c in ds.manifest["chunks"]),
          "n_chunks": len(ds.manifest["chunks"]),
      },
      "timing_s": {
          "total_wall_including_compile": stats.total_s,
          "compile": stats.compile_s,
          "trace_and_lower": stats.build_s,
          "simulate_and_write": stats.simulate_write_s,
          "host_write": stats.write_s,
          "chunk_done_since_start_of_loop": stats.chunk_done_s,
          "load_and_verify": load_s,
          "chunks_written": stats.chunks_written,
          "chunks_resumed": stats.chunks_resumed,
          "compiled_chunk_trajectories": stats.chunk_trajectories,
          "n_devices": stats.n_devices,
          "compilation_cache_dir": jax.config.jax_compilation_cache_dir,
          "definitions": "total_wall_including_compile: from the call of collect() to the "
                         "last chunk on disk, i.e. building the env, tracing, compiling, "
                         "simulating every chunk and writing it. simulate_and_write: the "
                         "chunk loop alone; writing chunk i overlaps simulating chunk i+1.",
      },
      "coverage": coverage.coverage_stats(ds),
  }
  if stats.chunks_written and not stats.chunks_resumed:
    summary["transitions_per_s_excluding_compile"] = (
        ds.n_trajectories * ds.n_steps / stats.simulate_write_s)
  if cfg.name == "paper":
    summary["target"] = {"total_wall_including_compile_s": TARGET_TOTAL_S,
                         "met": bool(stats.total_s < TARGET_TOTAL_S)}
  write_json(workdir / f"collect_{cfg.name}.json", summary)
  coverage.plot_coverage(ds, workdir / f"coverage_{cfg.name}.png")
  return summary
