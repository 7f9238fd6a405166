"""Where users wait, timed in one run: the closed loop's control step, the compile of its
programs and the paper dataset's cold collection, each in a ``before`` and an ``after``
form (``perf.json``, ``perf.md``). ``python -m experiments.bench_perf`` is its command line.

``before`` is the form in which Table I's episodes ran when this bench was written: the
MPC's rollout rematerialised and not unrolled (``control.remat=true``,
``control.unroll=1``). ``after`` is the form the run's config names (``control.remat``,
``control.unroll``) for the batched program; one task's episode keeps its activations
(``remat=False``), which fit at batch 1. Where both forms are the same program, the
figure is measured once and ``same_program`` says so. Its command line refuses to run
with a persistent compile cache on, so no compile is read from disk; the programs run in one
process in a fixed order (one task before and after, the batch before and after, the
dataset), so the first also pays the process's one-time tracing of the simulator.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp

from dlom_jax import config as config_lib
from dlom_jax.control import tasks as tasks_lib
from dlom_jax.control.benchmark import run_settings
from dlom_jax.control.strategies import Models, strategy_setting
from dlom_jax.report import timed_stages
from dlom_jax.sim import DLOEnv
from dlom_jax.sim.env import Workspace
from dlom_jax.utils import atomic_write_text, display_path, provenance, write_json

KEYS = ("closed_loop_ms_per_step_one_task", "closed_loop_s_per_step_table1_hybrid",
        "mjx_compile_s_max", "paper_dataset_cold_s", "demo_cpu_s", "device")

DEFINITIONS = {
    "closed_loop_ms_per_step_one_task":
        "one task's episode (the first task of the suites, the hybrid strategy): median wall "
        "ms of one control step, the MPC's solve and the simulator's step, over the segments "
        "after the first (which holds the compile), inside the episodes' own program",
    "closed_loop_s_per_step_table1_hybrid":
        "Table I's Hybrid program over every task of the suites at once: median wall s of "
        "one batched control step, over the segments after the first",
    "mjx_compile_s_max":
        "the longest compile among the form's MJX programs (its one-task and Table I "
        "closed-loop programs, and the collection's chunk program, which both forms share), "
        "with no persistent compile cache: for a closed-loop program its first segment's "
        "wall time less a steady segment's, for the collection its own compile time",
    "paper_dataset_cold_s":
        "the preset's dataset (data.n_trajectories x data.n_steps) collected into an empty "
        "directory: wall s from the call to the last chunk on disk, compile included, with "
        "no persistent compile cache",
    "solve_flops":
        "one control step's solve at the hybrid strategy's horizon and gradient steps: XLA's "
        "FLOP count of one gradient of the cost through the rollout, activations kept "
        "(1 step, plus horizon - 1 times the count at 2 steps less that at 1), times the "
        "gradient steps; achieved_flop_per_s_<form> divides it by that form's one-task "
        "control step (solve plus simulator step, so a lower bound on the solve's rate), "
        "fraction_of_peak_<form> by the card's datasheet peaks (PEAK_FLOP_PER_S)",
    "demo_cpu_s":
        "a make demo run's stage record (stages.json) named by --demo-before / "
        "--demo-after: from its earliest stage's start to its last stage's end, the report "
        "(redrawn on every call) left out; each stage's process start-up is not counted, "
        "and a run resumed after a stop would count the gap. Where and how it ran (2 CPU "
        "cores, a fresh clone) is the record's run's, not this bench's; null when no record "
        "is named (a GPU run cannot time it)",
}

BEFORE = (True, 1)  # (remat, unroll) of the episodes when this bench was written


def _segment_figures(timing: dict) -> tuple[float, float]:
  """(steady s per control step, compile s) from run_settings' timing of one fresh run:
  its own steady ``ms_per_control_step``, and the first segment less a steady one."""
  (segments,) = timing["segment_s"]
  if timing["ms_per_control_step"] is None:
    raise ValueError(f"the closed loop ran {len(segments)} segment(s): need 2 or more to "
                     "tell the compile from a steady step (bench.perf_segments)")
  step = timing["ms_per_control_step"] / 1e3
  return step, segments[0] - step * timing["segment_steps"]


def closed_loop_cost(env: DLOEnv, models: Models, suite: tasks_lib.TaskSuite,
                     cfg: config_lib.Config, remat: bool, unroll: int) -> dict:
  """One fresh run of the hybrid strategy's episodes over ``suite`` in the given rollout
  form, ``bench.perf_segments`` segments of ``control.segment_steps``: s per control step
  (steady) and the program's compile s."""
  seg = cfg.control.segment_steps
  cc = dataclasses.replace(cfg.control, remat=remat, unroll=unroll,
                           n_steps=seg * cfg.bench.perf_segments)
  setting = strategy_setting("hybrid", cc)
  _, timing = run_settings(env, models, [setting], suite, dataclasses.replace(cfg, control=cc))
  step, compile_s = _segment_figures(timing)
  return {"s_per_control_step": step, "compile_s": compile_s, "tasks": len(suite),
          "remat": remat, "unroll": unroll, "segment_s": timing["segment_s"][0],
          "devices": timing.get("devices")}


# Vendor datasheet peaks of the cards lent here (dense, no sparsity), FLOP/s: FP32 on the
# CUDA cores and TF32 on the tensor cores, which XLA uses for float32 matmuls at JAX's
# default precision.
PEAK_FLOP_PER_S = {"NVIDIA H100 80GB HBM3": {"fp32": 67e12, "tf32_tensor": 494.7e12},
                   "NVIDIA H200": {"fp32": 67e12, "tf32_tensor": 494.7e12}}


def gradient_flops(models: Models, suite: tasks_lib.TaskSuite, horizon: int,
                   workspace: Workspace | None = None) -> float:
  """XLA's count of the FLOPs of one gradient of the MPC's cost, |X̂_T - X^d|², through a
  rollout of ``horizon`` steps with its activations kept, for the suite's first task;
  with ``workspace`` the rollout projects its commands as the closed loop's does. The
  rollout is unrolled, as XLA's count of a loop is its body's once."""
  from dlom_jax.control.benchmark import solve_inputs
  from dlom_jax.control.mpc import shape_error
  dyn = models.dynamics if workspace is None else models.dynamics.for_plant(workspace)
  model = dataclasses.replace(dyn, unroll=horizon)
  history, past, pose, target = (x[0] for x in solve_inputs(suite, 1, model.history))

  def cost(actions):
    return shape_error(model, models.dynamics_params, history, past, pose, actions, target,
                       jnp.asarray(horizon), remat=False)

  compiled = jax.jit(jax.grad(cost)).lower(jnp.zeros((horizon, 3))).compile()
  analysis = compiled.cost_analysis()
  analysis = analysis[0] if isinstance(analysis, (list, tuple)) else analysis
  return float(analysis["flops"])


def solve_flops(models: Models, suite: tasks_lib.TaskSuite, horizon: int,
                grad_steps: int, workspace: Workspace | None = None) -> dict:
  """The FLOPs of one control step's solve: ``grad_steps`` gradients over ``horizon``
  steps, each the count at 1 step plus ``horizon - 1`` times the cost of one more step
  (the counts at 2 and 1 steps apart), so no long rollout is compiled unrolled."""
  one, two = (gradient_flops(models, suite, n, workspace) for n in (1, 2))
  per_gradient = one + (horizon - 1) * (two - one)
  return {"flops": grad_steps * per_gradient, "per_gradient": per_gradient,
          "per_extra_step": two - one, "horizon": horizon, "grad_steps": grad_steps}


def paper_dataset_cold(cfg: config_lib.Config) -> dict:
  """The preset's dataset collected into a fresh temporary directory (then deleted)."""
  from dlom_jax.data.collect import collect
  with tempfile.TemporaryDirectory() as tmp:
    stats = collect(cfg, Path(tmp) / "dataset", progress=False)
  return {"total_s": stats.total_s, "compile_s": stats.compile_s,
          "trajectories": cfg.data.n_trajectories, "steps": cfg.data.n_steps}


def demo_seconds(record: str | Path) -> float:
  """The wall span of a run's stage record: its last stage's end less the earliest start."""
  done = timed_stages(json.loads(Path(record).read_text()))
  if not done:
    raise ValueError(f"{record}: not a stage record with finished stages (stages.json)")
  for stage, v in done.items():
    if "wall_s" not in v or "at" not in v:
      raise ValueError(f"{record}: stage {stage!r} lacks its at or wall_s (recorded "
                       "before the wall time was kept)")
  ends = {k: datetime.datetime.fromisoformat(v["at"]).timestamp() for k, v in done.items()}
  return max(ends.values()) - min(ends[k] - v["wall_s"] for k, v in done.items())


def perf(cfg: config_lib.Config, models: Models, suites: dict[str, tasks_lib.TaskSuite],
         workdir: str | Path, demo_before: str | None = None,
         demo_after: str | None = None) -> dict:
  """Runs every measurement; writes ``perf.json`` (rewritten after each, so a cut-off run
  keeps what it measured) and ``perf.md``; returns the summary."""
  workdir = Path(workdir)
  env = DLOEnv(cfg.sim)
  joined = tasks_lib.join_suites(suites)
  after = (cfg.control.remat, cfg.control.unroll)
  out = {"provenance": provenance(), "preset": cfg.name, "definitions": DEFINITIONS,
         # None for cold compiles; experiments.bench_perf refuses to run with a cache.
         "compilation_cache_dir": jax.config.jax_compilation_cache_dir,
         "forms": {"before": {"remat": BEFORE[0], "unroll": BEFORE[1]},
                   "after": {"remat": after[0], "unroll": after[1],
                             "one_task": {"remat": False, "unroll": after[1]}}},
         "runs": {}, "before": {}, "after": {}}
  save = lambda: write_json(workdir / "perf.json", out)  # perf.md once all have run
  runs = out["runs"]
  one = joined.take([0])
  runs["one_task_before"] = closed_loop_cost(env, models, one, cfg, *BEFORE)
  save()
  runs["one_task_after"] = closed_loop_cost(env, models, one, cfg, False, after[1])
  setting = strategy_setting("hybrid", cfg.control)
  flops = solve_flops(models, one, setting.steps_per_waypoint, setting.grad_steps,
                      env.workspace)
  kind = jax.devices()[0].device_kind
  flops["peak_flop_per_s"] = PEAK_FLOP_PER_S.get(kind)
  for form in ("before", "after"):
    rate = flops["flops"] / runs[f"one_task_{form}"]["s_per_control_step"]
    flops[f"achieved_flop_per_s_{form}"] = rate
    if flops["peak_flop_per_s"]:
      flops[f"fraction_of_peak_{form}"] = {k: rate / v
                                           for k, v in flops["peak_flop_per_s"].items()}
  runs["solve_flops"] = flops
  save()
  runs["table1_before"] = closed_loop_cost(env, models, joined, cfg, *BEFORE)
  save()
  if after != BEFORE:
    runs["table1_after"] = closed_loop_cost(env, models, joined, cfg, *after)
    save()
  if cfg.bench.perf_dataset:
    runs["dataset"] = paper_dataset_cold(cfg)
    save()
  summarise(out, demo_before, demo_after)
  _write(out, workdir / "perf.json")
  return out


def _write(out: dict, path: Path) -> None:
  """perf.json at ``path`` and perf.md beside it."""
  write_json(path, out)
  atomic_write_text(path.with_name("perf.md"), perf_table(out))


def summarise_file(out: dict, path: str | Path, demo_before: str | None = None,
                   demo_after: str | None = None) -> dict:
  """:func:`summarise` of a perf.json's contents ``out``, read from ``path`` and written
  back there with perf.md beside it; the figures keep the run's provenance, and the step
  that added them up is recorded under ``summarised``. Returns ``out``."""
  summarise(out, demo_before, demo_after)
  out["summarised"] = {k: v for k, v in provenance().items()
                       if k in ("command", "commit", "date")}
  _write(out, Path(path))
  return out


# The measurements of a run, in the order perf() makes them.
RUNS = ("one_task_before", "one_task_after", "solve_flops", "table1_before", "table1_after",
        "dataset")


def summarise(out: dict, demo_before: str | None = None,
              demo_after: str | None = None) -> dict:
  """Fills ``out``'s ``before`` and ``after`` figures, ``same_program`` and
  ``not_measured`` from the measurements in ``out["runs"]``, in place; returns ``out``.

  :func:`perf`'s last step, and what makes a run cut off by a time limit usable: its
  perf.json keeps every measurement that finished, and a figure whose measurement is
  missing is None (listed in ``not_measured``; the compile maximum then spans the programs
  that were timed). The stage records named (``demo_*``) are kept in ``demo_records``,
  so a later call that names none reads the same ones."""
  runs = out["runs"]
  after = out["forms"]["after"]
  same = (after["remat"], after["unroll"]) == BEFORE
  records = out.setdefault("demo_records", {})
  for form, record in (("before", demo_before), ("after", demo_after)):
    if record:
      records[form] = display_path(record)
  forms = (("before", runs.get("one_task_before"), runs.get("table1_before"),
            records.get("before")),
           ("after", runs.get("one_task_after"),
            runs.get("table1_before" if same else "table1_after"), records.get("after")))
  for form, one_run, table, record in forms:
    compiles = [r["compile_s"] for r in (one_run, table, runs.get("dataset")) if r]
    out[form] = {
        "closed_loop_ms_per_step_one_task":
            1e3 * one_run["s_per_control_step"] if one_run else None,
        "closed_loop_s_per_step_table1_hybrid": table["s_per_control_step"] if table else None,
        "mjx_compile_s_max": max(compiles) if compiles else None,
        "paper_dataset_cold_s": runs["dataset"]["total_s"] if "dataset" in runs else None,
        "demo_cpu_s": demo_seconds(record) if record else None,
        "device": ", ".join(out["provenance"]["device"]["devices"])}
  out["same_program"] = {"closed_loop_s_per_step_table1_hybrid": same,
                         "paper_dataset_cold_s": "dataset" in runs}
  out["not_measured"] = [r for r in RUNS if r not in runs and not (same and r == "table1_after")]
  return out


def perf_table(out: dict) -> str:
  """``perf.md``: one row per figure, before, after and their ratio."""
  device = out["provenance"]["device"]
  lines = [f"# Where users wait (`{out['preset']}` preset)", "",
           f"`{out['provenance']['command']}` · commit `{out['provenance']['commit'][:7]}` · "
           f"{', '.join(device.get('devices', [])) or device.get('backend', '')} · "
           f"{out['provenance']['date']}", ""] + perf_rows(out)
  lines += ["", "Definitions:", ""] + [f"- `{k}`: {v}" for k, v in out["definitions"].items()]
  return "\n".join(lines) + "\n"


def perf_rows(out: dict) -> list[str]:
  """The figures' table, the solve's FLOP/s and what was not measured (perf.md's body,
  which the reproduction report repeats)."""
  lines = ["| figure | before | after | after / before |", "| --- | --- | --- | --- |"]
  for key in KEYS[:-1]:
    b, a = out["before"].get(key), out["after"].get(key)
    ratio = f"{a / b:.2f}" if a is not None and b else "–"
    same = " (one program)" if out.get("same_program", {}).get(key) else ""
    fmt = lambda v: "–" if v is None else f"{v:.3g}"
    lines.append(f"| `{key}`{same} | {fmt(b)} | {fmt(a)} | {ratio} |")
  flops = out.get("runs", {}).get("solve_flops")
  if flops:
    lines.append("")
    for form in ("before", "after"):
      rate, peak = flops.get(f"achieved_flop_per_s_{form}"), flops.get(f"fraction_of_peak_{form}")
      if rate is not None:
        share = "" if not peak else " (" + ", ".join(
            f"{v:.2%} of the {k} peak" for k, v in peak.items()) + ")"
        lines.append(f"- The solve, {form}: {rate:.3g} FLOP/s{share}.")
  if out.get("not_measured"):
    lines += ["", "Not measured in this run (it stopped first, or the measurement was off): "
              + ", ".join(f"`{r}`" for r in out["not_measured"]) + "."]
  return lines
