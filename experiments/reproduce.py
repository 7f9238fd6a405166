"""The whole pipeline, stage by stage, resumable, with a generated report.

    python -m experiments.reproduce --preset paper|quick|test [--workdir DIR]
        [--stages collect,transformers,...] [any --section.field=value]
    python -m experiments.reproduce --preset paper --workdir results --stages report

Stages, in order: ``collect`` (the dataset), ``transformers`` (P2FT, F2PT and the
alternatives), ``dynamics`` (the five dynamics models), ``prediction`` (their
multi-step errors), ``shape_control`` (Hybrid and P-MPC on the task suites), ``sweep``
(the MPC grid), ``ppo`` (the RL baseline; skipped with a message without the ``rl``
extra) and ``report``. Each stage writes under DIR and is recorded in
``DIR/stages.json`` once done. A stage that fails stops the run with its error, and
the same command resumes: finished stages are skipped, and the unfinished one picks up
from its own checkpoints (dataset chunks, training checkpoints, closed-loop segments).
``DIR/REPORT.md`` sets every result beside the paper's, with the device, commit, date
and config. The second form draws the report alone over a folder that holds the result
files of separate runs side by side, such as ``results/``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import sys
import traceback
from pathlib import Path

from dlom_jax import cli, config as config_lib
from dlom_jax.utils import atomic_write_text, enable_compilation_cache, mjx_xla_flags, utc_now

STAGES = ("collect", "transformers", "dynamics", "prediction", "shape_control", "sweep", "ppo",
          "report")


class StageError(RuntimeError):
  """A stage failed; rerunning the same command resumes it."""


def _run_stage(stage: str, cfg: config_lib.Config, workdir: Path, progress: bool) -> str | None:
  """Runs one stage; returns a note when it was skipped on purpose."""
  from experiments import (collect_data, eval_prediction, shape_control, sweep_mpc,
                           train_dynamics, train_transformers)
  data = workdir / "dataset"
  if stage == "collect":
    collect_data.collect_and_summarise(cfg, workdir, data, progress=progress)
  elif stage == "transformers":
    train_transformers.train_and_evaluate(cfg, workdir / "transformers", data, progress=progress)
  elif stage == "dynamics":
    train_dynamics.train_all(cfg, workdir / "dynamics", data, progress=progress)
  elif stage == "prediction":
    eval_prediction.evaluate(cfg, workdir / "dynamics", data, progress=progress)
  elif stage == "shape_control":
    shape_control.evaluate(cfg, workdir / "control", workdir / "transformers",
                           workdir / "dynamics")
  elif stage == "sweep":
    sweep_mpc.sweep(cfg, workdir / "control", workdir / "transformers", workdir / "dynamics")
  elif stage == "ppo":
    if importlib.util.find_spec("brax") is None:
      return "skipped: brax is not installed (pip install -e '.[rl]')"
    from experiments import train_ppo
    train_ppo.train_and_evaluate(cfg, workdir / "control")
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
    if record["config"] != resolved:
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


def _load(workdir: Path, stage_dir: str, name: str) -> tuple[dict | None, str]:
  """A stage's result and its folder relative to ``workdir`` ("" or ``stage_dir/``).

  A run of this module keeps each stage in its folder; ``results/`` holds the same files
  side by side (each from its own run), so the report reads either layout.
  """
  for rel in (f"{stage_dir}/", ""):
    path = workdir / rel / name
    if path.exists():
      return json.loads(path.read_text()), rel
  return None, ""


def _fmt(x, spec=".3g") -> str:
  if x is None:
    return "–"
  if isinstance(x, (list, tuple)):
    return ", ".join(_fmt(v, spec) for v in x)
  return format(x, spec)


def _prov(r: dict) -> str:
  p = r["provenance"]
  return (f"`{p['command']}` · commit `{p['commit'][:7]}` · "
          f"{', '.join(p['device']['devices'])} · {p['date']}")


def _sweep_time(t: dict) -> str:
  """How long a sweep took, from run_settings' timing (which a resumed run splits)."""
  runs = t.get("segment_s") or []
  step = t.get("ms_per_control_step")
  per_step = f"; {step:.0f} ms per control step of all its episodes" if step else ""
  if len(runs) > 1:
    return (f"{sum(map(sum, runs)):.1f} s of segments over {len(runs)} invocations, each "
            f"first segment with its compile{per_step}")
  return f"{t['wall_s']:.1f} s, compile included{per_step}"


def _shape_control_lines(sc: dict, pp: dict | None, d: str, workdir: Path, hold: int,
                         heading: str) -> list[str]:
  """The report's Table I section for one shape_control.json (its files in ``d``)."""
  lines = [heading, "", _prov(sc), "",
           f"MPC optimizer: {sc.get('optimizer', 'sgd')}.", "",
           "| strategy | success large | success small | RMSE (mm) | paper large | "
           "paper small | paper RMSE (mm) |", "| --- | --- | --- | --- | --- | --- | --- |"]
  for name, row in sc["table"].items():
    ours, paper = row.get("ours") or {}, row.get("paper") or {}
    lines.append(f"| {name} | {_fmt(ours.get('large'), '.1%')} | "
                 f"{_fmt(ours.get('small'), '.0%')} | {_fmt(ours.get('rmse_mm'), '.1f')} | "
                 f"{_fmt(paper.get('large'), '.1%')} | {_fmt(paper.get('small'), '.0%')} | "
                 f"{_fmt(paper.get('rmse_mm'))} |")
  ext = dict(sc["suites"].get("extended", {}).get("strategies", {}))
  if pp and "extended" in pp["suites"]:
    ext["rl"] = pp["suites"]["extended"]  # the RL row's run (ppo.json)
  if ext:
    lines += ["", "Extended suite (95% intervals):", "",
              "| strategy | tasks | success | interval | held success | mean RMSE (mm) | "
              "interval |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, s in ext.items():
      a = s["all"]
      held = _fmt(a.get("held_success_rate"), ".0%")
      lines.append(f"| {name} | {a['n']} | {a['success_rate']:.0%} | "
                   f"{_fmt(a['success_ci95'], '.2f')} | {held} "
                   f"| {_fmt(a['final_rmse_mm_mean'], '.1f')} | "
                   f"{_fmt(a['final_rmse_mm_ci95'], '.1f')} |")
    lines += ["", "Held success: below the threshold at each of the last "
              f"{sc.get('success_hold_steps', hold)} control steps "
              "(– where the run predates it)."]
  failed = {name: s["all"] for name, s in ext.items()
            if "failed_plan_rmse_mm_median" in s.get("all", {})}
  if failed:
    lines += ["", "Failed episodes of the extended suite: measured final RMSE against the "
              "RMSE the MPC's own plans predict (medians, mm; both high: the plans fall "
              "short; predicted low: the model is wrong):", "",
              "| strategy | failed | measured | plans' own |", "| --- | --- | --- | --- |"]
    for name, a in failed.items():
      # Older results lack the count: there the failures are the unsuccessful episodes.
      n_failed = a.get("failed_episodes", a["n"] - round(a["success_rate"] * a["n"]))
      lines.append(f"| {name} | {n_failed} | {_fmt(a['failed_final_rmse_mm_median'], '.1f')} "
                   f"| {_fmt(a['failed_plan_rmse_mm_median'], '.1f')} |")
  gifs = [f"[{name}]({d}shape_control_{name}.gif)" for name in sc["settings"]
          if (workdir / d / f"shape_control_{name}.gif").exists()]
  lines += ["", f"![errors]({d}shape_control_errors.png)",
            f"![snapshots]({d}shape_control_snapshots.png)", ""]
  if gifs:
    lines += ["Animations (one paper task per strategy): " + ", ".join(gifs) + ".", ""]
  return lines


def _latency_lines(lat: dict, heading: str) -> list[str]:
  """The report's section for one shape_control_latency.json."""
  period = lat["control_period_ms"]
  lines = [heading, "", _prov(lat), "",
           f"| solve | ms | against the {period:.0f} ms control period | ms per task |",
           "| --- | --- | --- | --- |"]
  for key, ms in lat["mpc_step_ms"].items():
    tasks = re.search(r"_b(\d+)", key)
    per_task = ms / int(tasks.group(1)) if tasks else None
    lines.append(f"| {key} | {ms:.1f} | {ms / period:.2f}× | {_fmt(per_task, '.2f')} |")
  lines.append("")
  return lines


def report(cfg: config_lib.Config, workdir: Path) -> str:
  """REPORT.md: every result of the run beside the paper's, with provenance."""
  lines = [f"# Reproduction report: preset `{cfg.name}`", "",
           f"Generated {utc_now()} by `python -m experiments.reproduce`. " + (
               "The resolved config is in [`config.json`](config.json)."
               if (workdir / "config.json").exists() else
               "The results come from separate runs; each section names its command, commit, "
               "device and date, and each run's config is in its JSON."), ""]
  col, _ = _load(workdir, ".", f"collect_{cfg.name}.json")
  if col:
    d, t = col["dataset"], col["timing_s"]
    lines += ["## Data", "", _prov(col), "",
              f"{d['n_trajectories']} trajectories × {d['n_steps']} steps "
              f"({d['n_unstable']} unstable) in {t['total_wall_including_compile']:.1f} s, "
              f"compile {t['compile']:.1f} s.", "",
              f"![coverage](coverage_{cfg.name}.png)", ""]
  tr, d = _load(workdir, "transformers", "transformers.json")
  if tr:
    lines += ["## Representation transformers (paper: Representation Transformers)", "",
              _prov(tr), "", "| model | ours | paper | inference (ms) | paper (ms) |",
              "| --- | --- | --- | --- | --- |"]
    for name, m in tr["models"].items():
      ours = m.get("mae", m.get("keypoint_error_mm"))
      paper = m["paper"].get("mae", m["paper"].get("keypoint_error_mm"))
      lines.append(f"| {name} | {_fmt(ours)} | {_fmt(paper)} | "
                   f"{_fmt(m['inference']['default_device']['median_ms'])} | "
                   f"{_fmt(m['paper']['inference_ms'])} |")
    lines += ["", f"![cases]({d}transformers_cases.png)", ""]
  dy, d = _load(workdir, "dynamics", "dynamics.json")
  if dy:
    lines += ["## Dynamics models (paper: Fig. 6 and 7)", "", _prov(dy), "",
              "| model | RMSE step 1 (mm) | step 20 (mm) | inference batch 1 (ms) |",
              "| --- | --- | --- | --- |"]
    for name, m in dy["models"].items():
      lines.append(f"| {name} | {_fmt(m['rmse_mm'][0])} | {_fmt(m['rmse_mm'][-1])} | "
                   f"{_fmt(m['inference_ms']['1'])} |")
    lines += ["", "| ratio | ours | paper |", "| --- | --- | --- |"]
    for key, r in dy["ratios"].items():
      lines.append(f"| {key} | {_fmt(r['ours'])} | {r['paper']} |")
    lines += ["", f"![rmse]({d}dynamics_rmse.png) ![time]({d}dynamics_time.png)", ""]
  sc, d = _load(workdir, "control", "shape_control.json")
  pp, d_pp = _load(workdir, "control", "ppo.json")
  hold = cfg.control.success_hold_steps
  if sc:
    lines += _shape_control_lines(sc, pp, d, workdir, hold,
                                  "## Shape control (paper: Table I, Figs. 9 and 10)")
  # results/ also keeps other runs of the experiment (another optimizer, another card), each
  # in its own folder, and other latency benches beside the first.
  for path in sorted(workdir.glob("shape_control_*/shape_control.json")):
    rel = f"{path.parent.name}/"
    lines += _shape_control_lines(json.loads(path.read_text()), None, rel, workdir, hold,
                                  f"### Shape control, another run: `{rel}`")
  lat, _ = _load(workdir, "control", "shape_control_latency.json")
  if lat:
    lines += _latency_lines(lat, "## MPC latency per control step")
  for path in sorted(workdir.glob("shape_control_latency_*.json")):
    lines += _latency_lines(json.loads(path.read_text()),
                            f"### MPC latency, another run: `{path.name}`")
  sw, d = _load(workdir, "control", "sweep_mpc.json")
  if sw:
    lines += ["## MPC sweep", "", _prov(sw), "",
              f"{sw['n_settings']} settings × {sw['n_tasks']} tasks ({sw['suite']} suite), "
              f"optimizer {sw.get('optimizer', 'sgd')}, in one program: "
              f"{_sweep_time(sw['timing'])} "
              f"([`{d}sweep_mpc.md`]({d}sweep_mpc.md)).", ""]
    table = workdir / d / "sweep_mpc.md"
    if table.exists():
      lines += [table.read_text().rstrip(), ""]
    from experiments.shape_control import PAPER_TABLE
    paper = PAPER_TABLE["hybrid"]
    lines += [f"The paper's Hybrid (Table I), for comparison: {paper['large']:.0%} large, "
              f"{paper['small']:.0%} small, {paper['rmse_mm']} mm.", ""]
    lines += [f"![sweep]({d}sweep_mpc.png)", ""]
  if pp:
    tr = pp["training"]
    steps = tr.get("checkpoint_env_steps") or tr.get("env_steps")
    lines += ["## PPO baseline", "", _prov(pp), "",
              f"Policy trained for {_fmt(steps, ',')} environment steps"
              f"{' in ' + str(tr['legs']) + ' legs' if tr.get('legs', 1) > 1 else ''}; "
              f"training throughput {_fmt(tr.get('env_steps_per_s'), '.0f')} environment "
              f"steps/s (evaluations included), brax's training-only rate "
              f"{_fmt(tr.get('training_sps_median'), '.0f')}.", ""]
    if pp.get("training_note"):
      lines += [f"Note: {pp['training_note']}.", ""]
    lines += [f"![curve]({d_pp}ppo_curve.png)", ""]
  missing = [what for what, r in (("data (collect)", col), ("transformers", tr),
                                   ("dynamics models (prediction)", dy),
                                   ("shape control (Table I)", sc), ("MPC sweep", sw),
                                   ("PPO baseline", pp)) if r is None]
  if missing:
    lines += ["## Not in this report", "",
              "No result file was found for: " + ", ".join(missing) + ". Run those stages "
              "(`--stages ...`) to add them.", ""]
  return "\n".join(lines) + "\n"


def _flags(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--stages", default=",".join(STAGES),
                      help=f"comma-separated subset of {','.join(STAGES)}")
  parser.add_argument("--no-progress", action="store_true")


def main(argv=None) -> None:
  mjx_xla_flags()
  cfg, args = cli.parse(__doc__, argv, default_preset="quick", add_arguments=_flags)
  enable_compilation_cache()
  stages = tuple(s for s in args.stages.split(",") if s)
  unknown = [s for s in stages if s not in STAGES]
  if unknown:
    raise SystemExit(f"--stages: unknown {unknown}; choose from {','.join(STAGES)}")
  workdir = Path(args.workdir or f"runs/reproduce_{cfg.name}")
  if stages == ("report",) and not (workdir / "stages.json").exists():
    # A folder of results from separate runs (such as results/): only the report is drawn,
    # and no stage record or config is written there.
    atomic_write_text(workdir / "REPORT.md", report(cfg, workdir))
    print(f"wrote {workdir / 'REPORT.md'}")
    return
  try:
    reproduce(cfg, workdir, stages, progress=not args.no_progress)
  except StageError as e:
    traceback.print_exception(e.__cause__)
    print(f"error: {e}", file=sys.stderr)
    raise SystemExit(1) from None
  print(f"wrote {workdir / 'REPORT.md'}" if "report" in stages else "done")


if __name__ == "__main__":
  main()
