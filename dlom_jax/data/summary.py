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
from dlom_jax.utils import display_path, provenance, write_json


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


def collect_equilibria_and_summarise(cfg: config_lib.Config, workdir: str | Path,
                                     dataset_path: str | Path | None = None,
                                     tasks_path: str | Path | None = None,
                                     progress: bool = True) -> dict:
  """Collects (or resumes) the equilibrium dataset, verifies it by loading it, and writes
  ``equilibria_<preset>.json`` (count, timing with compile apart, coverage, the checks of
  :func:`dlom_jax.data.equilibria.summarise`) and ``equilibria_<preset>.png``.

  ``tasks_path`` (a task file) adds the coverage of the wrenches the planner visits on
  its suites.
  """
  from dlom_jax.control.tasks import load_suites
  from dlom_jax.data import equilibria

  workdir = Path(workdir)
  dataset_path = Path(dataset_path) if dataset_path else workdir / "equilibria"
  suites = load_suites(tasks_path, cfg) if tasks_path else None  # refused before collecting
  cli.write_config(cfg, workdir)
  stats = equilibria.collect_equilibria(cfg, dataset_path, progress=progress)
  ds = load_dataset(dataset_path)
  if ds.kind != "equilibria":
    raise ValueError(f"{dataset_path}: a dataset of {ds.kind}, not of equilibria")
  summary = {
      "provenance": provenance(), "preset": cfg.name,
      "dataset": {"path": str(dataset_path), "id": ds.manifest["dataset_id"],
                  "bytes": sum(c["bytes"] for c in ds.manifest["chunks"]),
                  "n_chunks": len(ds.manifest["chunks"])},
      "timing_s": {
          "total_wall_including_compile": stats.total_s, "compile": stats.compile_s,
          "sample_poses_and_arcs": stats.sample_s, "simulate_and_write": stats.simulate_write_s,
          "chunks_written": stats.chunks_written, "chunks_resumed": stats.chunks_resumed,
          "compiled_chunk_equilibria": stats.chunk_equilibria, "n_devices": stats.n_devices,
          "physics_steps_per_equilibrium": stats.physics_steps_per_item,
          "definitions": "total_wall_including_compile: from the call of collect_equilibria() to "
                         "the last chunk on disk; a resumed call reports only its own part"},
      **equilibria.summarise(ds, suites),
  }
  if stats.chunks_written and not stats.chunks_resumed and stats.simulate_write_s > 0:
    summary["equilibria_per_s_excluding_compile"] = ds.n_trajectories / stats.simulate_write_s
  if tasks_path:
    summary["tasks"] = display_path(tasks_path)
  write_json(workdir / f"equilibria_{cfg.name}.json", summary)
  plot_equilibria(ds, workdir / f"equilibria_{cfg.name}.png", suites)
  return summary


def plot_equilibria(ds, path: str | Path, suites: dict | None = None, n_shapes: int = 300) -> None:
  """End poses, sample shapes and wrenches of an equilibrium dataset, with the wrenches
  the planner visits on the task suites (if given) over them (PNG)."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  import numpy as np

  from dlom_jax.data.equilibria import interpolated_task_wrenches
  from dlom_jax.utils import save_figure

  cfg = ds.config
  valid = ds.valid_trajectories()
  kp, wrench, pose = ds["keypoints"][valid], ds["wrench"][valid], ds["ee_pose"][valid]
  r_ws = (1.0 - cfg.sim.workspace_margin) * cfg.sim.length
  fig, axes = plt.subplots(1, 4, figsize=(20, 4.8))
  ax = axes[0]
  hb = ax.hexbin(pose[:, 0], pose[:, 1], gridsize=40, bins="log", cmap="viridis",
                 extent=(-r_ws, r_ws, -r_ws, r_ws))
  ax.add_patch(plt.Circle((0, 0), r_ws, fill=False, ls="--", color="k", lw=1))
  ax.set(title=f"end poses of {len(valid)} equilibria", xlabel="x (m)", ylabel="y (m)",
         aspect="equal")
  fig.colorbar(hb, ax=ax)
  ax = axes[1]
  pick = np.random.default_rng(0).choice(len(kp), size=min(n_shapes, len(kp)), replace=False)
  for i in pick:
    ax.plot(kp[i, :, 0], kp[i, :, 1], "-", color="C0", alpha=0.15, lw=1)
  ax.set(title=f"{len(pick)} random shapes", xlabel="x (m)", ylabel="y (m)", aspect="equal")
  visited = interpolated_task_wrenches(suites) if suites else None
  for ax, (i, j) in zip(axes[2:], ((0, 1), (0, 2))):
    names = ("Fx (N)", "Fy (N)", "Mz (N m)")
    ax.hexbin(wrench[:, i], wrench[:, j], gridsize=50, bins="log", cmap="Greys")
    if visited is not None:
      ax.plot(visited[:, i], visited[:, j], ".", color="tab:red", ms=2,
              label="planner's task wrenches")
      ax.legend(fontsize=7)
    ax.set(xlabel=names[i], ylabel=names[j], title="wrenches of the equilibria")
  fig.suptitle(f"equilibrium dataset {ds.manifest['dataset_id']} ({cfg.name} preset)")
  fig.tight_layout()
  save_figure(fig, path)
