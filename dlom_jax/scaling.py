"""Scaling over the devices of one host: data collection, the MPC sweep, training.

For each device count n (1, 2, 4, ... and the number of local devices, or
``bench.scaling_device_counts``) it runs on the first n local devices, in one process,
so every efficiency is against n = 1 of the same run:

* ``collect``: the preset's dataset times ``bench.scaling_data_factor`` (the paper's
  times 8), trajectories sharded over the devices (``dlom_jax.data.collect``), each
  device simulating ``data.chunk_trajectories`` per call. Fixed total work. Every
  dataset goes to a temporary directory (under ``$TMPDIR``) that is deleted afterwards.
* ``sweep``: the grid of :func:`dlom_jax.control.sweep.grid` on ``control.sweep_suite``, its tasks
  repeated to a multiple of every device count, the tasks sharded over the devices, for
  ``bench.scaling_sweep_segments`` closed-loop segments. Fixed total work.
* ``train``: data-parallel training steps of the dynamics model (``--model``) on the
  windows of ``dataset_path`` (default ``WORKDIR/dataset``, collected there if missing), the
  global batch ``dynamics.train.batch_size`` times n (weak scaling).

:func:`bench_scaling` writes ``WORKDIR/scaling.json`` (per part and device count: compile and
steady-state wall times, throughput and efficiency, with the definitions, devices, config and
provenance) and ``WORKDIR/scaling.png`` (efficiency against device count). A run of some
parts keeps the other parts of an earlier run of the same config, so the benchmark can
be split into runs within a time limit. On a CPU, forced host devices stand in for GPUs
(the models come from the test preset's pipeline; ``python -m experiments.bench_scaling``
is the command line):

    python -m experiments.reproduce --preset test --workdir runs/test \\
        --stages collect,transformers,dynamics
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python -m experiments.bench_scaling \\
        --preset test --dataset runs/test/dataset
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax import cli, config as config_lib
from dlom_jax.control import tasks as tasks_lib
from dlom_jax.control.benchmark import check_models, default_model_dirs, load_models, run_settings
from dlom_jax.control.sweep import grid
from dlom_jax.data import collect, load_dataset, open_dataset
from dlom_jax.sim import DLOEnv
from dlom_jax.train.dynamics import build_model, one_step_windows
from dlom_jax.train.trainer import initial_state, train_chunk_program
from dlom_jax.utils import (differences, display_path, provenance, read_json, save_figure,
                            write_json)


PARTS = ("collect", "sweep", "train")


# Fields compared between the n = 1 dataset and the sharded ones.
COMPARED = ("keypoints", "ee_pose", "actions", "wrench")


DEFINITIONS = {
    "n": "number of devices: the first n of jax.local_devices()",
    "efficiency": "collect and sweep (fixed total work): steady_s at n = 1 over steady_s at "
                  "n; train (weak scaling, the batch grows with n): samples_per_s at n over "
                  "n times samples_per_s at n = 1. 1 is perfect scaling; always against "
                  "n = 1 of the same run",
    "efficiency_including_compile": "collect and sweep: wall_s at n = 1 over wall_s at n",
    "collect.wall_s": "collect() from its call to the last chunk on disk: building the env, "
                      "tracing, compiling, simulating and writing every chunk",
    "collect.compile_s": "XLA compile of the chunk program (or its load from the persistent "
                         "compilation cache); trace_s is tracing and lowering",
    "collect.steady_s": "the chunk loop alone: simulating every chunk, writing chunk i "
                        "while chunk i+1 simulates",
    "collect.chunk_trajectories": "trajectories per compiled call: data.chunk_trajectories "
                                  "per device, so each device's batch stays the same",
    "collect.max_diff_vs_1": "largest absolute difference from the n = 1 dataset, per field "
                             "(m, rad, m/s, N and N m; wrench_rel is relative to the largest "
                             "|wrench| component); flags_equal: ee_clipped, unstable, "
                             "reset_bend, stiffness and damping identical",
    "sweep.wall_s": "run_settings() for this n: planning the waypoints, compiling and every "
                    "segment",
    "sweep.steady_segment_s": "shortest wall time of the segments after the first (each "
                              "control.segment_steps control steps of every episode); on "
                              "several devices the second segment compiles again, so three "
                              "segments are needed for a steady one",
    "sweep.steady_s": "steady_segment_s times the segments run: the run without compiles",
    "sweep.ms_per_control_step": "steady_segment_s over control.segment_steps: one control "
                                 "step of every episode at once",
    "sweep.compile_s": "wall_s - steady_s: the compiles of the planner and the segment "
                       "(twice on several devices) and one planning call",
    "sweep.max_rmse_diff_vs_1_m": "largest difference of any episode's RMSE to its target "
                                  "at any step from n = 1 (the tasks are the same)",
    "train.compile_s": "XLA compile of the chunk of bench.scaling_train_steps steps",
    "train.warmup_s": "the first call of the compiled chunk (placing the data on the "
                      "devices and running the steps); not part of the throughput",
    "train.steady_s": "the second call: bench.scaling_train_steps steps",
    "train.samples_per_s": "steps times the global batch over steady_s",
}


def device_counts(n_local: int, wanted: tuple[int, ...] = ()) -> list[int]:
  """1, 2, 4, ... below ``n_local`` and ``n_local``; or ``wanted`` with 1 added, sorted."""
  if wanted:
    bad = [n for n in wanted if not 1 <= n <= n_local]
    if bad:
      raise ValueError(f"bench.scaling_device_counts={wanted}: {bad} not in 1..{n_local}, the "
                       "number of local devices")
    return sorted({1, *wanted})
  counts = [2 ** i for i in range(n_local.bit_length()) if 2 ** i < n_local]
  return counts + [n_local]


def _efficiency(rows: list[dict], key: str, weak: bool = False) -> None:
  """Adds each row's efficiency against the first (n = 1) row's ``key``."""
  base = rows[0][key]
  for r in rows:
    if r[key] is None or base is None:
      r["efficiency"] = None
    elif weak:  # key is a throughput
      r["efficiency"] = r[key] / (r["n"] * base)
    else:  # key is a time for the same total work
      r["efficiency"] = base / r[key]


def bench_collect(cfg: config_lib.Config, devices: list, counts: list[int],
                  progress: bool = True) -> dict:
  """Collects data.n_trajectories x bench.scaling_data_factor trajectories on each count."""
  n_traj = cfg.data.n_trajectories * cfg.bench.scaling_data_factor
  rows, reference = [], None
  with tempfile.TemporaryDirectory(prefix="bench_scaling_") as tmp:
    for n in counts:
      data = dataclasses.replace(cfg.data, n_trajectories=n_traj,
                                 chunk_trajectories=cfg.data.chunk_trajectories * n)
      path = Path(tmp) / f"dataset_{n}"
      stats = collect(dataclasses.replace(cfg, data=data), path, devices=devices[:n],
                      progress=progress)
      row = {"n": n, "n_trajectories": n_traj, "chunk_trajectories": stats.chunk_trajectories,
             "chunks": stats.chunks_written, "wall_s": stats.total_s, "trace_s": stats.build_s,
             "compile_s": stats.compile_s, "steady_s": stats.simulate_write_s,
             "host_write_s": stats.write_s,
             "transitions_per_s": n_traj * cfg.data.n_steps / stats.simulate_write_s}
      arrays = load_dataset(path).arrays
      shutil.rmtree(path)  # the paper's x 8 is about half a gigabyte
      if reference is None:
        reference = arrays
      else:
        row["max_diff_vs_1"] = _max_diff(arrays, reference)
      rows.append(row)
      print(f"collect n={n}: {row['wall_s']:.1f} s, compile {row['compile_s']:.1f} s, "
            f"steady {row['steady_s']:.2f} s", flush=True)
  _efficiency(rows, "steady_s")
  wall_1 = rows[0]["wall_s"]
  for r in rows:
    r["efficiency_including_compile"] = wall_1 / r["wall_s"]
  return {"n_trajectories": n_traj, "n_steps": cfg.data.n_steps, "runs": rows}


def _max_diff(arrays: dict, reference: dict) -> dict:
  out = {k: float(np.abs(arrays[k] - reference[k]).max()) for k in COMPARED}
  out["wrench_rel"] = out["wrench"] / max(float(np.abs(reference["wrench"]).max()), 1e-30)
  out["flags_equal"] = all(np.array_equal(arrays[k], reference[k]) for k in
                           ("ee_clipped", "unstable", "reset_bend", "stiffness", "damping"))
  return out


def sweep_tasks(suite: tasks_lib.TaskSuite, factor: int, counts: list[int]) -> tasks_lib.TaskSuite:
  """The suite's tasks repeated to at least ``factor`` times its size, rounded up to a
  multiple of every count (so that every n shards them: see ``shard_tasks``)."""
  step = math.lcm(*counts)
  size = -(-len(suite) * factor // step) * step
  return suite.take(np.arange(size) % len(suite))


def sweep_segment_steps(n_steps: int, segment_steps: int, segments: int) -> int:
  """``segment_steps``, or its largest divisor of ``n_steps`` below it that still gives an
  episode of at least ``segments`` segments (a short episode of a small preset)."""
  for d in range(segment_steps, 0, -1):
    if n_steps % d == 0 and n_steps // d >= segments:
      return d
  return 1


def bench_sweep(cfg: config_lib.Config, devices: list, counts: list[int], transformers_dir,
                dynamics_dir, tasks_path, default_tasks_path) -> dict:
  """The MPC sweep's closed loop over the same (repeated) tasks on each count: those of a
  named ``tasks_path`` (which must exist), else drawn once into ``default_tasks_path``."""
  env = DLOEnv(cfg.sim)
  suite = tasks_lib.named_or_drawn_suites(env, cfg, tasks_path,
                                          default_tasks_path)[cfg.control.sweep_suite]
  models = load_models(transformers_dir, dynamics_dir, sim=cfg.sim)
  check_models(models, cfg)
  settings = grid(cfg.control)
  tasks = sweep_tasks(suite, cfg.bench.scaling_task_factor, counts)
  cc, segments = cfg.control, cfg.bench.scaling_sweep_segments
  if segments:
    seg = sweep_segment_steps(cc.n_steps, cc.segment_steps, segments)
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(
        cc, n_steps=min(cc.n_steps, segments * seg), segment_steps=seg))
  rows, reference = [], None
  for n in counts:
    out, timing = run_settings(env, models, settings, tasks, cfg, devices=devices[:n])
    seconds = timing["segment_s"][0]  # no resume file: a single invocation
    # The fastest, not the median: on several devices the second segment compiles again
    # (the carry comes back from the segment sharded otherwise than from the planner).
    steady = min(seconds[1:]) if len(seconds) > 1 else None
    total = None if steady is None else steady * len(seconds)
    row = {"n": n, "wall_s": timing["wall_s"], "first_segment_s": seconds[0],
           "steady_segment_s": steady, "segments": len(seconds), "steady_s": total,
           "compile_s": None if total is None else timing["wall_s"] - total,
           "ms_per_control_step": (None if steady is None
                                   else 1e3 * steady / cfg.control.segment_steps)}
    if reference is None:
      reference = out["rmse"]
    else:
      row["max_rmse_diff_vs_1_m"] = float(np.nanmax(np.abs(out["rmse"] - reference)))
    rows.append(row)
    print(f"sweep n={n}: {row['wall_s']:.1f} s, steady segment "
          f"{steady if steady is None else f'{steady:.2f}'} s", flush=True)
  _efficiency(rows, "steady_s")
  for r in rows:
    r["efficiency_including_compile"] = rows[0]["wall_s"] / r["wall_s"]
  return {"suite": cc.sweep_suite, "suite_tasks": len(suite), "n_tasks": len(tasks),
          "n_settings": len(settings), "episodes": len(settings) * len(tasks),
          "control_steps": cfg.control.n_steps, "segment_steps": cfg.control.segment_steps,
          "models": {"transformers": display_path(transformers_dir),
                     "dynamics": display_path(dynamics_dir)},
          "runs": rows}


def bench_train(cfg: config_lib.Config, devices: list, counts: list[int], dataset_path,
                model_name: str = "ea_pe_gat", progress: bool = True,
                collect_missing: bool = False) -> dict:
  """Data-parallel training throughput of ``model_name``, the batch scaled by each count."""
  ds = open_dataset(cfg, dataset_path, collect_missing=collect_missing, progress=progress)
  splits = ds.splits(cfg.data.split, cfg.data.split_seed)
  model = build_model(model_name, cfg, ds, splits["train"])
  train = jax.tree_util.tree_map(
      jnp.asarray, one_step_windows(ds, splits["train"], cfg.dynamics.history))
  n_train = len(train["actions"])
  params = model.init(jax.random.PRNGKey(cfg.dynamics.train.seed))
  steps, base = cfg.bench.scaling_train_steps, cfg.dynamics.train.batch_size
  rows = []
  for n in counts:
    tc = dataclasses.replace(cfg.dynamics.train, batch_size=base * n, data_parallel=True)
    program = train_chunk_program(model.loss, tc, n_train, devices[:n])
    # The chunk donates its state, which needs every leaf in a buffer of its own.
    state = jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), initial_state(params, tc))
    t0 = time.perf_counter()
    compiled = program.lower(state, train, steps).compile()
    t1 = time.perf_counter()
    # Placed once where the program wants them, so no call copies the windows again.
    state, data = jax.device_put((state, train), compiled.input_shardings[0])
    state, loss = jax.block_until_ready(compiled(state, data))
    t2 = time.perf_counter()
    state, loss = jax.block_until_ready(compiled(state, data))
    t3 = time.perf_counter()
    if not math.isfinite(float(loss)):
      raise FloatingPointError(f"train n={n}: the loss became {float(loss)}")
    del state, data
    row = {"n": n, "global_batch": tc.batch_size, "per_device_batch": base, "steps": steps,
           "compile_s": t1 - t0, "warmup_s": t2 - t1, "steady_s": t3 - t2,
           "steps_per_s": steps / (t3 - t2), "samples_per_s": steps * tc.batch_size / (t3 - t2),
           "loss": float(loss)}
    rows.append(row)
    print(f"train n={n}: compile {row['compile_s']:.1f} s, {row['samples_per_s']:.0f} "
          f"samples/s at batch {tc.batch_size}", flush=True)
  _efficiency(rows, "samples_per_s", weak=True)
  return {"model": model_name, "train_windows": n_train, "dataset": str(dataset_path),
          "runs": rows}


def plot(parts: dict, path: Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(figsize=(5.0, 3.6))
  counts = set()
  for name, part in parts.items():
    rows = [r for r in part["runs"] if r.get("efficiency") is not None]
    ax.plot([r["n"] for r in rows], [r["efficiency"] for r in rows], "o-", label=name)
    counts.update(r["n"] for r in rows)
  ax.axhline(1.0, color="k", ls=":", lw=0.8)
  ax.set(xscale="log", xlabel="devices", ylabel="scaling efficiency against 1 device",
         ylim=(0, None))
  ax.set_xticks(sorted(counts), [str(n) for n in sorted(counts)])
  ax.minorticks_off()
  ax.legend()
  fig.tight_layout()
  save_figure(fig, path)


def bench_scaling(cfg: config_lib.Config, workdir: str | Path, parts=PARTS,
                  transformers_dir=None, dynamics_dir=None, tasks_path=None, dataset_path=None,
                  model_name: str = "ea_pe_gat", progress: bool = True) -> dict:
  """Runs the chosen parts on every device count; writes ``scaling.json`` and ``scaling.png``."""
  unknown = set(parts) - set(PARTS)
  if unknown or not parts:
    raise ValueError(f"parts {sorted(unknown) or 'none'}: choose from {PARTS}")
  cfg.bench.validate()  # also checked by cli.parse; a config built in code may skip that
  workdir = Path(workdir)
  out_path = workdir / "scaling.json"
  resolved = config_lib.to_dict(cfg)
  done = {}
  if out_path.exists():  # keep parts measured by an earlier run of the same config
    earlier = read_json(out_path, lambda r: isinstance(r, dict) and "parts" in r,
                        "a bench_scaling result")
    # Another config's parts would be replaced part by part: refused, so that nothing
    # already written is lost.
    diffs = differences(earlier.get("config"), json.loads(json.dumps(resolved)), "config")
    if diffs:
      raise ValueError(f"{out_path} holds a run of another config ({len(diffs)} "
                       f"difference(s), first: {diffs[0]}); use another workdir, or move "
                       "that file away")
    done = earlier["parts"]
  cli.write_config(cfg, workdir)
  devices = jax.local_devices()
  counts = device_counts(len(devices), cfg.bench.scaling_device_counts)
  t_dir, d_dir = default_model_dirs(cfg.name)
  here = {"provenance": provenance(), "devices": [str(d) for d in devices], "counts": counts,
          "compilation_cache_dir": jax.config.jax_compilation_cache_dir}
  for part in (p for p in PARTS if p in parts):
    print(f"[{part}] on {counts} device(s)", flush=True)
    if part == "collect":
      result = bench_collect(cfg, devices, counts, progress)
    elif part == "sweep":
      result = bench_sweep(cfg, devices, counts, transformers_dir or t_dir, dynamics_dir or d_dir,
                           tasks_path, workdir / "tasks.npz")
    else:
      result = bench_train(cfg, devices, counts, dataset_path or workdir / "dataset",
                           model_name, progress, collect_missing=dataset_path is None)
    done[part] = {**here, **result}
    summary = {"provenance": here["provenance"], "preset": cfg.name, "devices": here["devices"],
               "device_counts": counts, "definitions": DEFINITIONS, "config": resolved,
               "parts": {p: done[p] for p in PARTS if p in done}}
    write_json(out_path, summary)  # after every part: a later one may hit a time limit
  plot(summary["parts"], workdir / "scaling.png")
  return summary
