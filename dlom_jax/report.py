"""REPORT.md: every result beside the paper's, with its command, commit, device and date.

:func:`report` reads the result files of one pipeline run (each stage in its folder) or
of a folder that keeps separate runs' files side by side, such as ``results/``.
"""

from __future__ import annotations

import re
from pathlib import Path

from dlom_jax import config as config_lib
from dlom_jax.control import robustness
from dlom_jax.control.benchmark import PAPER_TABLE, SHAPE_CONTROL_KIND, is_shape_control
from dlom_jax.utils import read_json, utc_now


# What the sections read first, for the files whose library has no kind check of its own:
# a file of another kind is named, not a KeyError deep in a table.
def _has(*keys: str):
  return lambda r: isinstance(r, dict) and set(keys) <= set(r)


SOLVERS_KIND = (_has("provenance", "suites", "latency_ms"),
                "an mpc_solvers.json: it lacks 'provenance', 'suites' or 'latency_ms'")
HANDOVER_KIND = (_has("provenance", "handover", "n_steps"),
                 "a handover.json: it lacks 'provenance', 'handover' or 'n_steps'")
ROBUSTNESS_KIND = (robustness.is_results, "a robustness.json: it lacks 'curves' or 'suites'")
# The training section reads these; the RL row of Table I checks its own (is_ppo_results).
PPO_KIND = (_has("provenance", "training"), "a ppo.json: it lacks 'provenance' or 'training'")


def _load(workdir: Path, stage_dir: str, name: str,
          kind: tuple | None = None) -> tuple[dict | None, str]:
  """A stage's result and its folder relative to ``workdir`` ("" or ``stage_dir/``);
  ``kind`` = (is_kind, what) refuses a file of another kind by name.

  A run of this module keeps each stage in its folder; ``results/`` holds the same files
  side by side (each from its own run), so the report reads either layout.
  """
  for rel in (f"{stage_dir}/", ""):
    path = workdir / rel / name
    if path.exists():
      return read_json(path, *(kind or ())), rel
  return None, ""


def _fmt(x, spec=".3g") -> str:
  if x is None:
    return "–"
  if isinstance(x, (list, tuple)):
    return ", ".join(_fmt(v, spec) for v in x)
  return format(x, spec)


def _prov(r: dict) -> str:
  p = r["provenance"]
  if p.get("merged"):  # experiments.merge_shape_control: each part's own provenance
    return (f"Merged by `{p['command']}` ({p['date']}) from: "
            + "; ".join(_prov({"provenance": part}) for part in p["parts"]))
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
           "MPC solvers: " + ", ".join(sc.get("solvers") or [sc.get("optimizer", "sgd")]) + ".",
           "",
           "| strategy | success large | success small | RMSE (mm) | paper large | "
           "paper small | paper RMSE (mm) |", "| --- | --- | --- | --- | --- | --- | --- |"]
  table = dict(sc["table"])
  if pp:  # ppo.json is the RL row's source; a row merged in earlier may be another run's
    table["rl"] = pp["table"]["rl"]
  for name, row in table.items():
    ours, paper = row.get("ours") or {}, row.get("paper") or {}
    lines.append(f"| {name} | {_fmt(ours.get('large'), '.1%')} | "
                 f"{_fmt(ours.get('small'), '.0%')} | {_fmt(ours.get('rmse_mm'), '.1f')} | "
                 f"{_fmt(paper.get('large'), '.1%')} | {_fmt(paper.get('small'), '.0%')} | "
                 f"{_fmt(paper.get('rmse_mm'))} |")
  if pp:
    lines += ["", f"The RL row and its extended-suite row: `ppo.json`, {_prov(pp)}."]
  ext = dict(sc["suites"].get("extended", {}).get("strategies", {}))
  if pp and "extended" in pp["suites"]:
    ext["rl"] = pp["suites"]["extended"]  # the RL row's run (ppo.json)
  if ext:
    lines += ["", "Extended suite (95% intervals):", "",
              "| strategy | tasks | success | interval | held success | mean RMSE (mm) | "
              "interval | peak clamp force, median / max (N) |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, s in ext.items():
      a = s["all"]
      held = _fmt(a.get("held_success_rate"), ".0%")
      peak = (f"{_fmt(a['peak_clamp_force_n_median'])} / {_fmt(a['peak_clamp_force_n_max'])}"
              if "peak_clamp_force_n_median" in a else "–")
      lines.append(f"| {name} | {a['n']} | {a['success_rate']:.0%} | "
                   f"{_fmt(a['success_ci95'], '.2f')} | {held} "
                   f"| {_fmt(a['final_rmse_mm_mean'], '.1f')} | "
                   f"{_fmt(a['final_rmse_mm_ci95'], '.1f')} | {peak} |")
    lines += ["", "Held success: below the threshold at each of the last "
              f"{sc.get('success_hold_steps', hold)} control steps; peak clamp force: each "
              "episode's largest |[Fx, Fy]| of the true wrench, what the tension guard "
              f"(control.max_tension = {sc.get('max_tension', 0):g} N, 0: off; a setting "
              "labelled @max_tension=N ran under N) bounds (– where the run predates them)."
              + (f" The loop held still on the target below {1e3 * sc['hold_tol']:g} mm of "
                 "measured shape error (control.hold_tol)." if sc.get("hold_tol") else "")]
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
  diagnosis = workdir / d / "hybrid_failures.json"
  if diagnosis.exists():
    lines += _failure_lines(read_json(diagnosis), d)
  gifs = [f"[{name}]({d}shape_control_{name}.gif)" for name in sc["settings"]
          if (workdir / d / f"shape_control_{name}.gif").exists()]
  parts = [""]
  if sc["provenance"].get("merged"):  # its parts' figures, one folder per part, in order
    parts = [f"{folder}/" for folder in sc.get("part_dirs", [])
             if (workdir / d / folder / "shape_control_errors.png").exists()]
  lines += [""] + [line for part in parts for line in (
      f"![errors]({d}{part}shape_control_errors.png)",
      f"![snapshots]({d}{part}shape_control_snapshots.png)")] + [""]
  if gifs:
    lines += ["Animations (one paper task per strategy): " + ", ".join(gifs) + ".", ""]
  return lines


def _failure_lines(diag: dict, d: str) -> list[str]:
  """The failed large tasks of each Hybrid row, by cause (experiments.diagnose_hybrid)."""
  lines = ["",
           f"What stops the failed large tasks ([hybrid_failures.json]({d}hybrid_failures.json); "
           "plans: the MPC's own plans predicted the failure; infeasible: a waypoint the exact "
           "map cannot hold; outside: an input outside the learned maps' trained range; "
           "reference: solved by position-only MPC with the same solver):", "",
           "| suite | strategy | failed | plans | model | infeasible | outside | reference |",
           "| --- | --- | --- | --- | --- | --- | --- | --- |"]
  for suite, rows in diag["suites"].items():
    for name, r in rows.items():
      lines.append(f"| {suite} | {name} | {r['failed_large']} of {r['large_tasks']} | "
                   f"{r['cause_plan']} | {r['cause_model']} | {r['with_infeasible_waypoint']} "
                   f"| {r['outside_trained_range']} | {r['reference_solved']} |")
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


def _solver_lines(ms: dict, d: str) -> list[str]:
  """The report's section for mpc_solvers.json (experiments.mpc_solvers)."""
  suites = list(ms["suites"])
  lines = ["## MPC solvers at equal compute (ours)", "", _prov(ms), ""]
  lat = ms["latency_ms"].get("provenance", {})
  # Points read back from earlier calls may have run on other cards: the batched times
  # compare only within one, so each row names its own.
  lines += [("Written from a stopped run's finished points (`--finished-only`). "
             if ms.get("finished_only") else "")
            + f"One task's solve was measured at commit `{str(lat.get('commit', '?'))[:7]}` "
            f"on {ms['latency_ms'].get('device', '?')}; each point's episodes, and its "
            "batched closed loop's time, on the card its row names.", ""]
  lines += ["| solver | budget | strategy | one task's solve (ms) | batched closed loop (ms "
            "per step) | " + " | ".join(f"{s} large (held)" for s in suites)
            + " | episodes on |",
            "| --- | --- | --- | --- | --- |" + " --- |" * (len(suites) + 1)]
  def not_run(r: dict, why: str) -> str:
    return (f"| {r['solver']} | {r['budget']} | {why} | "
            f"{_fmt(r['ms_per_control_step_one_task'], '.1f')} | – |"
            + " – |" * (len(suites) + 1))

  for r in ms["runs"]:
    if not r.get("strategy"):  # a skipped point, in files from before the skipped list
      lines.append(not_run(r, f"skipped: {r['skipped']}"))
      continue
    cells = [f"{_fmt(r[s]['large']['success_rate'], '.1%')} "
             f"({_fmt(r[s]['large'].get('held_success_rate'), '.1%')})"
             if s in r and "large" in r[s] else "–" for s in suites]
    lines.append(f"| {r['solver']} | {r['budget']} | {r['strategy']} | "
                 f"{_fmt(r['ms_per_control_step_one_task'], '.1f')} | "
                 f"{_fmt(r.get('ms_per_control_step_batched'), '.0f')} | "
                 + " | ".join(cells) + f" | {r.get('device') or '–'} |")
  lines += [not_run(r, r["why"]) for r in ms.get("skipped", [])]
  n = ", ".join(f"{s}: {v['n_large']} large of {v['n_tasks']}" for s, v in ms["suites"].items())
  lines += ["", f"Tasks: {n}. Budget: iterations per control step.", "",
            f"![solvers]({d}mpc_solvers.png)", ""]
  return lines


def _robustness_lines(rb: dict, d: str, title: str = "## Robustness (ours)",
                      figure: str | None = "robustness.png") -> list[str]:
  """The report's section for robustness.json (experiments.robustness), or for another
  run of it under ``title``, with its ``figure`` (None: none kept)."""
  suite = next(iter(rb["suites"]))
  soak = rb["soak"]
  guard = rb.get("max_tension") or 0
  hold = rb.get("hold_tol") or 0
  lines = [title, "", _prov(rb), ""] + ([
      f"With the tension guard on (control.max_tension = {guard:g} N).", ""] if guard else []) + ([
      f"With the hold on the target on (control.hold_tol = {1e3 * hold:g} mm).", ""]
      if hold else []) + [
           f"| strategy | perturbation | {suite} large | held | peak clamp force, median "
           "/ largest (N) |", "| --- | --- | --- | --- | --- |"]
  for c in rb["curves"]:
    large = c[suite].get("large", {})
    lines.append(f"| {c['strategy']} | {c['label']} | {_fmt(large.get('success_rate'), '.1%')} "
                 f"| {_fmt(large.get('held_success_rate'), '.1%')} | "
                 f"{_fmt(large.get('peak_clamp_force_n_median'), '.3g')} / "
                 f"{_fmt(large.get('peak_clamp_force_n_max'), '.3g')} |")
  programs = soak.get("programs", 1)  # a merged file's parts ran one program each
  lines += ["", f"Soak: {soak['unstable']} unstable and {soak['non_finite']} non-finite of "
            f"{soak['episodes']} episodes in "
            f"{'one program' if programs == 1 else f'{programs} programs'} "
            "(each counted as a failure).", ""]
  if figure:
    lines += [f"![robustness]({d}{figure})", ""]
  return lines


def _handover_lines(ho: dict, title: str) -> list[str]:
  """The report's section for a handover.json (experiments.handover): each strategy's
  success, held success and median final error on each suite's large tasks."""
  hc, hold = ho["handover"], ho.get("hold_tol") or 0
  lines = [title, "", _prov(ho), "",
           f"The policy drives for the first {hc['steps']} of {ho['n_steps']} control steps, "
           f"then {hc['strategy']} ({hc['solver']}) finishes"
           + (f", holding on the target below {1e3 * hold:g} mm" if hold else "") + ".", "",
           "| strategy | suite | large tasks | success | held | final RMSE, median (mm) |",
           "| --- | --- | --- | --- | --- | --- |"]
  for row in ho["rows"]:
    for suite in ho["suites"]:
      large = row[suite].get("large")
      if large:
        lines.append(f"| {row['strategy']} | {suite} | {large['n']} | "
                     f"{_fmt(large['success_rate'], '.1%')} | "
                     f"{_fmt(large.get('held_success_rate'), '.1%')} | "
                     f"{_fmt(large['final_rmse_mm_median'], '.3g')} |")
  return lines + [""]


def _headroom_lines(r: dict, rel: str, figure: str | None = None) -> list[str]:
  """The report's section for one plan_headroom.json or model_loop.json
  (experiments.plan_headroom): each solver's median RMSE at the recorded steps, and how many
  episodes are below the success threshold at the last one."""
  loop = "control_steps" in r
  what = "rmse_mm" if loop else "plan_rmse_mm"
  tol = r["success_tol_mm"]
  rows = r["solvers"]
  steps = list(next(iter(rows.values()))[f"median_{what}"])
  lines = [f"### `{rel}`", "", _prov(r), "",
           (f"{r['control_steps']} control steps of the MPC, {r['grad_steps']} gradient steps "
            "each, with the learned model as the plant; the RMSE to the goal"
            if loop else "Gradient steps on one control step's plan; the plan's RMSE to the "
            "goal as the learned model predicts it")
           + f", from `{r['states']}` ({r['episodes']} episodes, horizon {r['horizon']}).", "",
           f"| solver | median (mm) at step {' / '.join(steps)} | below {tol:g} mm at step "
           f"{steps[-1]} |", "| --- | --- | --- |"]
  for key, row in rows.items():
    lines.append(f"| {key} | " + " / ".join(_fmt(row[f'median_{what}'][s], '.3g')
                                            for s in steps)
                 + f" | {row['episodes_below_success_tol'][steps[-1]]} of {r['episodes']} |")
  return lines + [""] + ([f"![{rel}]({figure})", ""] if figure else [])


def _scope_lines(cfg: config_lib.Config, workdir: Path) -> list[str]:
  """What a preset smaller than the paper's can show, and which large tasks it solved."""
  if cfg.name == "paper":
    return []
  cc = cfg.control
  travel = (f" whose gripper travel at u_max takes at most {cc.tasks.max_travel_steps} of them"
            if cc.tasks.max_travel_steps else "")
  lines = ["## What this preset shows", "",
           f"The `{cfg.name}` preset is the pipeline in miniature: a rod of "
           f"{cfg.sim.n_capsules} capsules, models trained for {cfg.dynamics.train.steps} "
           f"(dynamics) and {cfg.transformers.train.steps} (transformers) steps, and episodes "
           f"of {cc.n_steps} control steps on tasks{travel}. It shows that every stage runs "
           "end to end and resumes, and whether the controllers can solve a task with such "
           "models. Its rates are not the paper's: those need the paper preset on a GPU.", ""]
  sc, _ = _load(workdir, "control", "shape_control.json", (is_shape_control, SHAPE_CONTROL_KIND))
  if sc:
    solved = [f"`{name}` {round(r['large']['success_rate'] * r['large']['n'])} of "
              f"{r['large']['n']} ({suite} suite)"
              for suite, entry in sc["suites"].items()
              for name, r in entry["strategies"].items()
              if r.get("large", {}).get("success_rate")]
    lines += [("Large tasks solved in this run: " + ", ".join(solved) + "."
               if solved else "No strategy solved a large task in this run."), ""]
  return lines


def timed_stages(record: dict) -> dict:
  """The finished stages of a stage record (``stages.json``'s contents), stage -> entry,
  the report left out: it is redrawn on every call, so its time is not the run's."""
  return {k: v for k, v in (record.get("done") or {}).items() if k != "report"}


def _beside_lines(workdir: Path) -> list[str]:
  """Which stages a run with ``reproduce --jobs`` > 1 ran (the report left out): their
  timings, the latency bench's included, may have been taken on shared cores."""
  record = workdir / "stages.json"
  done = timed_stages(read_json(record)) if record.exists() else {}
  shared = {s: v["jobs"] for s, v in done.items() if v.get("jobs", 1) > 1}
  if not shared:
    return []
  return [f"Stages run up to {max(shared.values())} at a time (`--jobs`): "
          f"{', '.join(shared)}. Their timings in this report, the MPC latency's included, "
          "were taken while another stage may have shared the cores; time a stage alone "
          "(`--jobs 1`) to compare it.", ""]


def report(cfg: config_lib.Config, workdir: Path) -> str:
  """REPORT.md: every result of the run beside the paper's, with provenance."""
  lines = [f"# Reproduction report: preset `{cfg.name}`", "",
           f"Generated {utc_now()} by `python -m experiments.reproduce`. " + (
               "The resolved config is in [`config.json`](config.json)."
               if (workdir / "config.json").exists() else
               "The results come from separate runs; each section names its command, commit, "
               "device and date, and each run's config is in its JSON."), ""]
  lines += _scope_lines(cfg, workdir) + _beside_lines(workdir)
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
  eq, d = _load(workdir, "equilibria", f"equilibria_{cfg.name}.json")
  if eq:
    t = eq["timing_s"]
    pairs = eq["shared_pose_pairs"]
    lines += ["## Equilibrium dataset (ours: the static map's training data)", "", _prov(eq), "",
              f"{eq['n_valid']} of {eq['n_equilibria']} equilibria settled and stable "
              f"({eq['n_unsettled']} unsettled, {eq['n_unstable']} unstable) in "
              f"{t['total_wall_including_compile']:.1f} s, compile {t['compile']:.1f} s. Of "
              f"{pairs['n']} pairs sharing an end pose, "
              f"{_fmt(pairs['fraction_on_different_equilibria'], '.0%')} ended on different "
              "equilibria. The exact static map reproduces the stored shapes to a median "
              f"{_fmt(eq['exact_map_check']['mean_keypoint_error_mm']['p50'])} mm.", ""]
    cov = eq.get("task_wrench_coverage")
    if cov:
      lines += [f"Of the {cov['n_visited']} wrenches the planner visits on the task suites, "
                f"{_fmt(cov['fraction_inside_the_datasets_p0.5_p99.5_box'], '.0%')} lie inside "
                "the dataset's 0.5–99.5 percentile box.", ""]
    lines += [f"![equilibria]({d}equilibria_{cfg.name}.png)", ""]
  st, d = _load(workdir, "static", "transformers_static.json")
  if st:
    sets = [k for k in ("heldout_equilibria", "task_equilibria", "moving_test_split")
            if k in st["sets"]]
    lines += ["## Static P2FT and F2PT (ours: trained on equilibria)", "", _prov(st), "",
              "| model | " + " | ".join(s.replace("_", " ") for s in sets) + " |",
              "| --- |" + " --- |" * len(sets)]
    for name, m in st["models"].items():
      cells = [_fmt(m[s].get("keypoint_error_mm", m[s].get("mae"))) if s in m else "–"
               for s in sets]
      lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "F2PT: mean keypoint error (mm); P2FT: MAE of [Fx, Fy, Mz] (N, N, N m). "
              f"The paper: F2PT {st['paper']['f2pt']['keypoint_error_mm']} mm, P2FT "
              f"{_fmt(st['paper']['p2ft']['mae'])}, on its moving data.", "",
              f"![static cases]({d}transformers_static_cases.png)", ""]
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
  sc, d = _load(workdir, "control", "shape_control.json", (is_shape_control, SHAPE_CONTROL_KIND))
  pp, d_pp = _load(workdir, "control", "ppo.json", PPO_KIND)
  hold = cfg.control.success_hold_steps
  if sc:
    lines += _shape_control_lines(sc, pp, d, workdir, hold,
                                  "## Shape control (paper: Table I, Figs. 9 and 10)")
  # results/ also keeps other runs of the experiment (another optimizer, another card), each
  # in its own folder, and other latency benches beside the first.
  for path in sorted(workdir.glob("shape_control_*/shape_control.json")):
    rel, other = f"{path.parent.name}/", read_json(path)
    title = f"### Shape control, another run: `{rel}`"
    if not is_shape_control(other):
      lines += [title, "", f"Not {SHAPE_CONTROL_KIND}: left out.", ""]
      continue
    lines += _shape_control_lines(other, None, rel, workdir, hold, title)
  lat, _ = _load(workdir, "control", "shape_control_latency.json")
  if lat:
    lines += _latency_lines(lat, "## MPC latency per control step")
  for path in sorted(workdir.glob("shape_control_latency_*.json")):
    lines += _latency_lines(read_json(path),
                            f"### MPC latency, another run: `{path.name}`")
  ms, d = _load(workdir, "control", "mpc_solvers.json", SOLVERS_KIND)
  if ms:
    lines += _solver_lines(ms, d)
  rb, d = _load(workdir, "control", "robustness.json", ROBUSTNESS_KIND)
  if rb:
    lines += _robustness_lines(rb, d)
  for path in sorted(workdir.glob("robustness_*.json")):  # other runs, in results/
    other = read_json(path)
    title = f"### Robustness, another run: `{path.name}`"
    if not (robustness.is_results(other) and "soak" in other):
      lines += [title, "", "Not a robustness run's file (no `curves`, `soak` or `suites`): "
                "left out.", ""]
      continue
    figure = path.with_suffix(".png")
    lines += _robustness_lines(other, "", title, figure.name if figure.exists() else None)
  ho, d = _load(workdir, "control", "handover.json", HANDOVER_KIND)
  if ho:
    lines += _handover_lines(ho, "## Policy first, MPC to finish (ours)")
  for path in sorted(workdir.glob("handover_*/handover.json")):  # runs kept in results/
    lines += _handover_lines(read_json(path, *HANDOVER_KIND),
                             f"### Policy first, MPC to finish: `{path.parent.name}`")
  headroom = [p for pattern in ("plan_headroom*.json", "plan_headroom_*/*/plan_headroom.json",
                                 "model_loop*.json", "model_loop_*/*/model_loop.json")
              for p in sorted(workdir.glob(pattern))]
  if headroom:  # experiments.plan_headroom's runs, kept in results/
    lines += ["## How far the solver takes a plan (ours)", "",
              "`plan_headroom.json`: what more gradient steps make of one control step's plan; "
              "`model_loop.json`: the MPC's closed loop with the learned model as the plant, "
              "so that no model error is left and whatever stalls is the solver's. "
              "[docs/control.md](../docs/control.md) reads them.", ""]
    for path in headroom:
      run, rel = read_json(path), path.relative_to(workdir).as_posix()
      if not (isinstance(run, dict) and run.get("solvers") and "success_tol_mm" in run):
        lines += [f"### `{rel}`", "", "Not a plan_headroom run's file (no `solvers`): left out.",
                  ""]
        continue
      figure = path.with_suffix(".png")
      lines += _headroom_lines(run, rel,
                               figure.relative_to(workdir).as_posix() if figure.exists() else None)
  pf, d = _load(workdir, "control", "perf.json")
  if pf:
    from dlom_jax.control.perf import perf_rows  # here: perf imports this module
    added = pf.get("summarised")
    lines += ["## Where users wait (speed bench)", "", _prov(pf), ""] + ([
        f"Its figures were added up from the measurements it kept, after the run, by "
        f"`{added['command']}` · commit `{added['commit'][:7]}` · {added['date']}.",
        ""] if added else []) + perf_rows(pf) + [
        "", f"Each figure's definition is in [`{d}perf.md`]({d}perf.md).", ""]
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
    paper = PAPER_TABLE["hybrid"]
    lines += [f"The paper's Hybrid (Table I), for comparison: {paper['large']:.0%} large, "
              f"{paper['small']:.0%} small, {paper['rmse_mm']} mm.", ""]
    lines += [f"![sweep]({d}sweep_mpc.png)", ""]
  if pp:
    ppo_tr = pp["training"]
    steps = ppo_tr.get("checkpoint_env_steps") or ppo_tr.get("env_steps")
    lines += ["## PPO baseline", "", _prov(pp), "",
              f"Policy trained for {_fmt(steps, ',')} environment steps"
              f"{' in ' + str(ppo_tr['legs']) + ' legs' if ppo_tr.get('legs', 1) > 1 else ''}; "
              f"training throughput {_fmt(ppo_tr.get('env_steps_per_s'), '.0f')} "
              f"environment steps/s (evaluations included), brax's training-only rate "
              f"{_fmt(ppo_tr.get('training_sps_median'), '.0f')}.", ""]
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
