"""The whole pipeline, stage by stage, resumable, with a generated report.

Stages, in order: ``collect`` (the dataset), ``transformers`` (P2FT, F2PT and the
alternatives), ``equilibria`` (the equilibrium dataset), ``statics`` (P2FT and F2PT trained
on it), ``dynamics`` (the five dynamics models), ``prediction`` (their multi-step errors),
``shape_control`` (the strategies on the task suites), ``sweep`` (the MPC grid), ``ppo``
(the RL baseline; skipped with a message without the ``rl`` extra) and ``report``. :func:`reproduce` runs each under its work directory and records it in
``stages.json`` once done. A stage that fails stops the run with its error, and the same
call resumes: finished stages are skipped, and the unfinished one picks up from its own
checkpoints (dataset chunks, training checkpoints, closed-loop segments). The report
(:func:`dlom_jax.report.report`) sets every result beside the paper's.
``python -m experiments.reproduce`` is its command line.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from dlom_jax import cli, config as config_lib
from dlom_jax.report import report
from dlom_jax.utils import atomic_write_text, utc_now

STAGES = ("collect", "transformers", "equilibria", "statics", "dynamics", "prediction",
          "shape_control", "sweep", "ppo", "report")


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
  elif stage == "shape_control":
    static = workdir / "static"  # the equilibrium-trained pair, once its stage has run
    benchmark.shape_control(cfg, workdir / "control", workdir / "transformers",
                            workdir / "dynamics",
                            static_dir=static if (static / "f2pt" / "card.json").exists() else None)
  elif stage == "sweep":
    sweep.sweep(cfg, workdir / "control", workdir / "transformers", workdir / "dynamics")
  elif stage == "ppo":
    if importlib.util.find_spec("brax") is None:
      return "skipped: brax is not installed (pip install -e '.[rl]')"
    from dlom_jax.rl import evaluate
    evaluate.train_and_evaluate(cfg, workdir / "control")
  elif stage == "report":
    atomic_write_text(workdir / "REPORT.md", report(cfg, workdir))
  else:
    raise ValueError(f"stage {stage!r}: choose from {STAGES}")
  return None


def reproduce(cfg: config_lib.Config, workdir: str | Path, stages=STAGES,
              progress: bool = True) -> dict:
  """Runs the stages not yet done; returns the stage record."""
  workdir = Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  record_path = workdir / "stages.json"
  resolved = json.loads(config_lib.to_json(cfg))
  record = {"config": resolved, "done": {}}
  if record_path.exists():
    record = json.loads(record_path.read_text())
    try:  # a record from before a field was added holds its default: the same run
      recorded = json.loads(config_lib.to_json(config_lib.from_dict(config_lib.Config,
                                                                    record["config"])))
    except config_lib.ConfigError as e:
      raise StageError(f"{workdir} holds a run of a config this version cannot read ({e}); "
                       "use another --workdir or delete it") from None
    if recorded != resolved:
      raise StageError(f"{workdir} holds a run of a different config; use another --workdir "
                       "or delete it")
  cli.write_config(cfg, workdir)
  for stage in stages:
    if stage in record["done"] and stage != "report":  # the report is redrawn every time
      print(f"[{stage}] done at {record['done'][stage]['at']}, skipped", flush=True)
      continue
    print(f"[{stage}] running", flush=True)
    try:
      note = _run_stage(stage, cfg, workdir, progress)
    except Exception as e:
      record["failed"] = {"stage": stage, "error": f"{type(e).__name__}: {e}", "at": utc_now()}
      atomic_write_text(record_path, json.dumps(record, indent=2) + "\n")
      raise StageError(f"stage {stage!r} failed ({type(e).__name__}: {e}); fix the cause and "
                       "rerun the same command to resume from it") from e
    record.pop("failed", None)
    record["done"][stage] = {"at": utc_now(), **({"note": note} if note else {})}
    atomic_write_text(record_path, json.dumps(record, indent=2) + "\n")
    if note:
      print(f"[{stage}] {note}", flush=True)
  return record
