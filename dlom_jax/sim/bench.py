"""Simulator throughput: MJX on the default backend against multithreaded C MuJoCo.

Writes ``bench_sim.json`` with, per backend and batch size, control steps/s,
physics steps/s and compile seconds; the same workload on C MuJoCo
(``mujoco.rollout`` on every CPU core); ``speedup_vs_cpu``; and
``paper_dataset_seconds``, the time to simulate the paper's 3000 trajectories x 150
control steps in one batched program. Timings are medians of ``bench.repeats`` runs.
``python -m experiments.bench_sim`` is its command line.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax.config import Config
from dlom_jax.sim import DLOEnv, reference
from dlom_jax.utils import provenance, write_json


def benchmark_actions(cfg: Config, batch: int, steps: int, seed: int = 0) -> np.ndarray:
  """(batch, steps, 3) random velocities within half of u_max (a reachable random walk)."""
  rng = np.random.default_rng(seed)
  return (0.5 * rng.uniform(-1, 1, (batch, steps, 3)) * np.asarray(cfg.sim.u_max)).astype(
      np.float32)


def _timed(fn, repeats: int) -> list[float]:
  out = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    out.append(time.perf_counter() - t0)
  return out


def bench_mjx(env: DLOEnv, batch: int, steps: int, repeats: int) -> dict:
  """Compile and run one batched rollout program of ``steps`` control steps."""
  s0 = jax.jit(env.reset)()
  states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), s0)
  actions = jnp.asarray(benchmark_actions(Config(sim=env.cfg), batch, steps))
  rollout = jax.jit(jax.vmap(lambda s, a: env.rollout(s, a)[1]))
  t0 = time.perf_counter()
  compiled = rollout.lower(states, actions).compile()
  compile_s = time.perf_counter() - t0
  traj = compiled(states, actions)  # warm-up run
  jax.block_until_ready(traj)
  times = _timed(lambda: compiled(states, actions), repeats)
  med = statistics.median(times)
  n_ctrl = batch * steps
  return {
      "batch": batch, "control_steps": steps, "compile_s": compile_s, "run_s_median": med,
      "run_s_all": times, "control_steps_per_s": n_ctrl / med,
      "physics_steps_per_s": n_ctrl * env.cfg.n_substeps / med,
      "unstable_fraction": float(np.asarray(traj.unstable[:, -1]).mean()),
  }


def bench_c(env: DLOEnv, batch: int, steps: int, repeats: int, nthread: int) -> dict:
  cfg = env.cfg
  s0 = jax.jit(env.reset)()
  qpos0 = np.repeat(np.asarray(s0.data.qpos, np.float64)[None], batch, axis=0)
  actions = benchmark_actions(Config(sim=cfg), batch, steps).astype(np.float64)
  controls = reference.servo_controls(cfg, actions)
  state0 = reference.initial_state(env.mj_model, qpos0)
  import mujoco
  datas = [mujoco.MjData(env.mj_model) for _ in range(nthread)]
  reference.rollout(env.mj_model, state0, controls[:, :cfg.n_substeps], nthread, datas)  # warm-up
  times = _timed(lambda: reference.rollout(env.mj_model, state0, controls, nthread, datas)[0],
                 repeats)
  med = statistics.median(times)
  n_ctrl = batch * steps
  return {
      "batch": batch, "control_steps": steps, "threads": nthread, "run_s_median": med,
      "run_s_all": times, "control_steps_per_s": n_ctrl / med,
      "physics_steps_per_s": n_ctrl * cfg.n_substeps / med,
  }


def paper_dataset(env: DLOEnv, trajectories: int, steps: int) -> dict:
  """Wall time of the whole paper-size batch in one program, compile reported apart."""
  out = bench_mjx(env, trajectories, steps, repeats=1)
  return {"trajectories": trajectories, "control_steps": steps, "compile_s": out["compile_s"],
          "seconds_excluding_compile": out["run_s_median"],
          "unstable_fraction": out["unstable_fraction"]}


def bench_sim(cfg: Config, workdir: Path, command: str | None = None) -> dict:
  """Runs every measurement, rewriting bench_sim.json after each so none is lost."""
  env = DLOEnv(cfg.sim)
  b = cfg.bench
  backend = jax.default_backend()
  nthread = os.cpu_count() or 1
  workdir.mkdir(parents=True, exist_ok=True)
  result = {"provenance": provenance(command),
            "config": {"sim": dataclasses.asdict(cfg.sim), "bench": dataclasses.asdict(b)},
            "physics_steps_per_control_step": cfg.sim.n_substeps, "mjx": {backend: []},
            "c_mujoco": []}
  save = lambda: write_json(workdir / "bench_sim.json", result)

  if b.paper_trajectories > 0:  # 0 skips it (each batch shape costs a fresh compile)
    paper = paper_dataset(env, b.paper_trajectories, b.paper_steps)
    result["paper_dataset"] = paper
    result["paper_dataset_seconds"] = paper["seconds_excluding_compile"]
    print(f"{paper['trajectories']} trajectories x {paper['control_steps']} steps: "
          f"{paper['seconds_excluding_compile']:.2f} s (+ {paper['compile_s']:.1f} s compile)",
          flush=True)
    save()
  for batch in b.cpu_batch_sizes:
    row = bench_c(env, batch, b.n_control_steps, b.repeats, nthread)
    result["c_mujoco"].append(row)
    print(f"C MuJoCo x{nthread} threads batch={batch:5d}: {row['control_steps_per_s']:10.1f} "
          f"control steps/s, {row['physics_steps_per_s']:12.1f} physics steps/s", flush=True)
    save()
  best_c = max(r["physics_steps_per_s"] for r in result["c_mujoco"])
  for batch in b.batch_sizes:
    row = bench_mjx(env, batch, b.n_control_steps, b.repeats)
    result["mjx"][backend].append(row)
    print(f"mjx[{backend}] batch={batch:5d}: {row['control_steps_per_s']:10.1f} control steps/s, "
          f"{row['physics_steps_per_s']:12.1f} physics steps/s, compile {row['compile_s']:.1f} s",
          flush=True)
    best_mjx = max(r["physics_steps_per_s"] for r in result["mjx"][backend])
    result["speedup_vs_cpu"] = {
        "definition": "best MJX physics steps/s over the batch sizes run / best multithreaded "
                      "C MuJoCo physics steps/s over its batch sizes; same machine, workload "
                      "and timestep",
        "value": best_mjx / best_c}
    save()
  print(f"speedup vs C MuJoCo: {result['speedup_vs_cpu']['value']:.1f}x", flush=True)
  return result
