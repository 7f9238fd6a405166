"""The whole pipeline, stage by stage, resumable, with a generated report.

Stages, in order: ``collect`` (the dataset), ``dynamics`` (the five dynamics models),
``transformers`` (P2FT, F2PT and the alternatives), ``equilibria`` (the equilibrium
dataset), ``statics`` (P2FT and F2PT trained on it), ``prediction`` (the dynamics models'
multi-step errors), ``tasks`` (the task suites, ``control/tasks.npz``), ``shape_control``
(the strategies on them), ``sweep`` (the MPC grid), ``ppo`` (the RL baseline; skipped with
a message without the ``rl`` extra) and ``report``. :func:`reproduce` runs each under its
work directory and records it in ``stages.json`` once done, with its wall time. A stage
that fails stops the run with its error, and the same call resumes: finished stages are
skipped, and the unfinished one picks up from its own checkpoints (dataset chunks,
training checkpoints, closed-loop segments). The report (:func:`dlom_jax.report.report`)
sets every result beside the paper's. ``python -m experiments.reproduce`` is its command
line.

With ``jobs`` > 1 the stages run in that many processes at once, each starting as soon as
the stages it reads (:data:`DEPENDS`) are done. XLA compiles a program on one core, and
compiling is most of a CPU run's time, so two jobs on two cores shorten it; the timings
that stages record are then taken beside another stage's work.
"""

from __future__ import annotations

import concurrent.futures
import importlib.util
import json
import multiprocessing
import os
import sys
import time
from pathlib import Path
from typing import Callable

from dlom_jax import cli, config as config_lib
from dlom_jax.report import report
from dlom_jax.utils import atomic_write_text, provenance, utc_now

# A stage's note that starts so: it did no work (brax missing, say) and runs again next time.
SKIPPED = "skipped"

# With jobs > 1 the stages that may start do so in this order: the dynamics models come
# before the transformers because they head the run's longest path (collect, dynamics,
# shape_control).
STAGES = ("collect", "dynamics", "transformers", "equilibria", "statics", "prediction",
          "tasks", "shape_control", "sweep", "ppo", "report")
# The stages whose outputs each stage reads; a stage waits only for those of them that the
# run was asked for.
DEPENDS = {
    "collect": (), "transformers": ("collect",), "equilibria": (),
    "statics": ("collect", "transformers", "equilibria"), "dynamics": ("collect",),
    "prediction": ("dynamics",), "tasks": (),
    # shape_control runs the equilibrium-trained planner when statics has written it.
    "shape_control": ("transformers", "statics", "dynamics", "tasks"),
    "sweep": ("transformers", "dynamics", "tasks"), "ppo": ("tasks",),
    "report": STAGES[:-1]}


class StageError(RuntimeError):
  """A stage failed; rerunning the same command resumes it."""


def _run_stage(stage: str, cfg: config_lib.Config, workdir: Path, progress: bool) -> str | None:
  """Runs one stage; returns a note when it was skipped on purpose."""
  # Imported here: each stage pulls in only what it needs (brax for ppo, say).
  from dlom_jax.control import benchmark, sweep
  from dlom_jax.data import summary
  from dlom_jax.train import dynamics, representation
  data = workdir / "dataset"
  if stage == "collect":
    summary.collect_and_summarise(cfg, workdir, data, progress=progress)
  elif stage == "transformers":
    representation.train_and_evaluate(cfg, workdir / "transformers", data, progress=progress)
  elif stage == "equilibria":
    summary.collect_equilibria_and_summarise(cfg, workdir / "equilibria", progress=progress)
  elif stage == "statics":
    from dlom_jax.train import static
    static.train_static(cfg, workdir / "static", workdir / "equilibria" / "equilibria",
                        moving_dataset=data, moving_models=workdir / "transformers",
                        progress=progress)
  elif stage == "dynamics":
    dynamics.train_all(cfg, workdir / "dynamics", data, progress=progress)
  elif stage == "prediction":
    dynamics.evaluate_prediction(cfg, workdir / "dynamics", data, progress=progress)
  elif stage == "tasks":
    from dlom_jax.control import tasks
    from dlom_jax.sim import DLOEnv
    tasks.open_or_make_suites(DLOEnv(cfg.sim), cfg, workdir / "control" / "tasks.npz")
  elif stage == "shape_control":
    static = workdir / "static"  # the equilibrium-trained pair, once its stage has run
    benchmark.shape_control(cfg, workdir / "control", workdir / "transformers",
                            workdir / "dynamics",
                            static_dir=static if (static / "f2pt" / "card.json").exists() else None)
  elif stage == "sweep":
    sweep.sweep(cfg, workdir / "control", workdir / "transformers", workdir / "dynamics")
  elif stage == "ppo":
    if importlib.util.find_spec("brax") is None:
      return f"{SKIPPED}: brax is not installed (pip install -e '.[rl]')"
    from dlom_jax.rl import evaluate
    evaluate.train_and_evaluate(cfg, workdir / "control")
  elif stage == "report":
    atomic_write_text(workdir / "REPORT.md", report(cfg, workdir))
  else:
    raise ValueError(f"stage {stage!r}: choose from {STAGES}")
  return None


def ready_stages(waiting: list[str], running) -> list[str]:
  """The stages of ``waiting`` (in order) that may start: none of the stages they read
  (:data:`DEPENDS`) is still waiting or ``running``."""
  busy = set(waiting) | set(running)
  return [s for s in waiting if busy.isdisjoint(DEPENDS[s])]


def _stage_process(stage: str, cfg: config_lib.Config, workdir: Path, cache_dir: str | None,
                   argv: list[str]) -> tuple[str | None, float]:
  """A stage in a process of its own (``jobs`` > 1): (its note, its wall time in s).
  ``argv``: the command line of the run, which the stage's provenance records."""
  sys.argv, sys.orig_argv = argv[1:], argv
  # Two processes on one GPU must not each take most of its memory up front.
  os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
  if cache_dir:
    from dlom_jax.utils import enable_compilation_cache
    enable_compilation_cache(cache_dir)
  t0 = time.perf_counter()
  note = _run_stage(stage, cfg, workdir, progress=False)
  return note, time.perf_counter() - t0


def reproduce(cfg: config_lib.Config, workdir: str | Path, stages=STAGES,
              progress: bool = True, jobs: int = 1) -> dict:
  """Runs the stages not yet done, ``jobs`` at a time (see :data:`DEPENDS`); returns the
  stage record."""
  if jobs < 1:
    raise ValueError(f"jobs={jobs}: need at least 1")
  unknown = [s for s in stages if s not in STAGES]
  if unknown:
    raise ValueError(f"stages {unknown}: choose from {STAGES}")
  workdir = Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  record_path = workdir / "stages.json"
  resolved = config_lib.as_saved(cfg)
  record = {"config": resolved, "done": {}}
  if record_path.exists():
    record = json.loads(record_path.read_text())
    try:  # a record from before a field was added holds its default: the same run
      recorded = config_lib.as_saved(config_lib.from_dict(config_lib.Config, record["config"]))
    except config_lib.ConfigError as e:
      raise StageError(f"{workdir} holds a run of a config this version cannot read ({e}); "
                       "use another --workdir or delete it") from None
    if recorded != resolved:
      raise StageError(f"{workdir} holds a run of a different config; use another --workdir "
                       "or delete it")
  cli.write_config(cfg, workdir)
  todo = []
  for stage in stages:
    done = record["done"].get(stage)
    # The report is redrawn every time, and a skipped stage is tried again.
    if done and stage != "report" and not done.get("note", "").startswith(SKIPPED):
      print(f"[{stage}] done at {record['done'][stage]['at']}, skipped", flush=True)
    else:
      todo.append(stage)

  def finish(stage: str, note: str | None, wall: float) -> None:
    record.pop("failed", None)
    # jobs: how many stages could run at once, so a report can say whose times were
    # taken beside another stage's work.
    # With its command and commit: a run resumed after a commit mixes stages of two
    # commits. No device: with jobs > 1 this process runs no stage (each stage's own
    # results record theirs), and must not take a GPU's memory from the stages.
    prov = provenance(with_device=False)
    record["done"][stage] = {"at": utc_now(), "wall_s": round(wall, 1), "jobs": jobs,
                             **({"note": note} if note else {}),
                             "provenance": {k: prov[k] for k in ("command", "commit")}}
    atomic_write_text(record_path, json.dumps(record, indent=2) + "\n")
    print(f"[{stage}] {note}" if note else f"[{stage}] done in {wall:.0f} s", flush=True)

  def fail(stage: str, e: BaseException) -> StageError:
    record["failed"] = {"stage": stage, "error": f"{type(e).__name__}: {e}", "at": utc_now()}
    atomic_write_text(record_path, json.dumps(record, indent=2) + "\n")
    return StageError(f"stage {stage!r} failed ({type(e).__name__}: {e}); fix the cause and "
                      "rerun the same command to resume from it")

  if jobs == 1:
    for stage in todo:
      print(f"[{stage}] running", flush=True)
      t0 = time.perf_counter()
      try:
        note = _run_stage(stage, cfg, workdir, progress)
      except Exception as e:
        raise fail(stage, e) from e
      finish(stage, note, time.perf_counter() - t0)
    return record
  _run_parallel(todo, jobs, cfg, workdir, finish, fail)
  return record


def _run_parallel(todo: list[str], jobs: int, cfg: config_lib.Config, workdir: Path,
                  finish: Callable, fail: Callable) -> None:
  """The stages of ``todo``, each in a fresh process once its dependencies among them are
  done, at most ``jobs`` at once. After a failure no stage starts; those running finish."""
  import jax
  cache_dir = jax.config.jax_compilation_cache_dir
  argv = list(getattr(sys, "orig_argv", sys.argv))
  waiting, running, error = list(todo), {}, None
  # spawn, not fork: JAX is not fork-safe, and a fresh process per stage frees its memory.
  with concurrent.futures.ProcessPoolExecutor(
      jobs, mp_context=multiprocessing.get_context("spawn"), max_tasks_per_child=1) as pool:
    while waiting or running:
      ready = ready_stages(waiting, running) if error is None else []
      for stage in ready[:jobs - len(running)]:
        print(f"[{stage}] running", flush=True)
        running[stage] = pool.submit(_stage_process, stage, cfg, workdir, cache_dir, argv)
        waiting.remove(stage)
      if not running:
        break  # a failure left the rest waiting
      done, _ = concurrent.futures.wait(running.values(),
                                        return_when=concurrent.futures.FIRST_COMPLETED)
      for stage in [s for s, f in running.items() if f in done]:
        try:
          note, wall = running.pop(stage).result()
        except Exception as e:
          if error is None:
            error = (stage, e)
          continue
        finish(stage, note, wall)
  if error is not None:
    raise fail(*error) from error[1]
