"""The shape-control experiments run end to end on the test preset."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from dlom_jax.config import apply_overrides, get_preset


def test_pipeline_runs_end_to_end_and_resumes_after_a_failure(tmp_path, monkeypatch):
  from dlom_jax import pipeline, report as report_lib
  from dlom_jax.control import sweep as sweep_mpc
  cfg = apply_overrides(get_preset("test"), [
      "--transformers.models=p2ft,f2pt", "--transformers.train.steps=50",
      "--transformers.train.eval_every=50", "--dynamics.models=ea_pe_gat",
      "--dynamics.train.steps=50"]).validate()
  stages = ("collect", "transformers", "dynamics", "tasks", "shape_control", "sweep", "report")
  real_sweep = sweep_mpc.sweep

  def broken(*args, **kwargs):
    raise RuntimeError("injected failure")
  monkeypatch.setattr(sweep_mpc, "sweep", broken)
  with pytest.raises(pipeline.StageError, match="stage 'sweep' failed .*injected failure"):
    pipeline.reproduce(cfg, tmp_path, stages, progress=False)
  record = json.loads((tmp_path / "stages.json").read_text())
  assert record["failed"]["stage"] == "sweep" and "shape_control" in record["done"]
  monkeypatch.setattr(sweep_mpc, "sweep", real_sweep)
  done_at = record["done"]["shape_control"]["at"]
  record = pipeline.reproduce(cfg, tmp_path, stages, progress=False)  # resumes at the sweep
  assert record["done"]["shape_control"]["at"] == done_at and "failed" not in record
  assert set(record["done"]) == set(stages)
  other = apply_overrides(cfg, ["--seed=1"]).validate()
  with pytest.raises(pipeline.StageError, match="different config"):
    pipeline.reproduce(other, tmp_path, stages, progress=False)

  results = json.loads((tmp_path / "control" / "shape_control.json").read_text())
  # What a merge compares: the episodes' length and success threshold.
  assert (results["n_steps"], results["success_tol"]) == (cfg.control.n_steps,
                                                          cfg.control.success_tol)
  tc = cfg.control.tasks
  for name in ("hybrid", "p_mpc", "hybrid_anchored"):
    for suite, n in (("paper", tc.n_large + tc.n_small), ("extended", tc.n_extended)):
      entry = results["suites"][suite]["strategies"][name]
      rows = entry["tasks"]
      assert entry["all"]["n"] == len(rows) == n
      # The summaries are the per-task rows', and a row's success is its final RMSE's.
      for row in rows:
        assert row["success"] == (row["final_rmse_mm"] < 1e3 * cfg.control.success_tol)
        assert row["final_rmse_mm"] == pytest.approx(row["rmse_mm_curve"][-1], abs=0.01)
      assert entry["all"]["success_rate"] == pytest.approx(np.mean([r["success"] for r in rows]))
      # Each episode's peak clamp force (the true wrench's largest |[Fx, Fy]|) is kept.
      assert 0 < entry["all"]["peak_clamp_force_n_median"] <= entry["all"][
          "peak_clamp_force_n_max"] < 10.0
      large = [r for r in rows if r["large"]]
      if large:
        assert entry["large"]["success_rate"] == pytest.approx(
            np.mean([r["success"] for r in large]))
    table = results["table"][name]
    paper_rows = results["suites"]["paper"]["strategies"][name]["tasks"]
    assert table["ours"]["rmse_mm"] == pytest.approx(
        np.mean([r["final_rmse_mm"] for r in paper_rows]))
    assert (table["paper"] is not None) == (name != "hybrid_anchored")
  assert set(results["mpc_step_ms"]) == {"hybrid_h3_b1", "hybrid_h3_b1_no_remat", "hybrid_h3_b4"}
  assert results["success_hold_steps"] == cfg.control.success_hold_steps
  for f in ("shape_control.json", "shape_control_errors.png", "shape_control_snapshots.png",
            "shape_control_hybrid.gif", "shape_control_p_mpc.gif", "tasks.npz", "config.json"):
    assert (tmp_path / "control" / f).exists(), f
  assert not list((tmp_path / "control").glob("*.resume.npz"))  # removed once done
  # One program per horizon: Hybrid's 3 steps, P-MPC's 6.
  programs = results["timing"]["programs"]
  assert programs["h3"]["settings"] == ["hybrid", "hybrid_anchored"]
  assert programs["h6"]["settings"] == ["p_mpc"]
  for p in programs.values():  # each invocation's times with the devices that ran it
    assert len(p["segment_devices"]) == len(p["segment_s"]) and "cpu" in p["segment_devices"][0]

  sweep = json.loads((tmp_path / "control" / "sweep_mpc.json").read_text())
  assert sweep["n_settings"] == len(sweep_mpc.grid(cfg.control)) == len(sweep["rows"])
  # Best first: by success, then by the lower mean final error.
  order = [(-r["summary"]["all"]["success_rate"],
            r["summary"]["all"]["final_rmse_mm_mean"] or float("inf"))
           for r in sweep["rows"]]
  assert order == sorted(order) and len(set(order)) > 1, order
  assert (tmp_path / "control" / "sweep_mpc.md").read_text().count("\n") == 2 + len(sweep["rows"])
  assert np.isfinite(sweep["timing"]["wall_s"])
  report = (tmp_path / "REPORT.md").read_text()
  for section in ("## Data", "## Representation transformers", "## Shape control",
                  "## MPC sweep", "| hybrid |", "| hybrid_anchored |", "commit `",
                  "control.max_tension = 0 N"):
    assert section in report, section
  assert "No result file was found for: dynamics models (prediction), PPO baseline." in report
  # The latency alone, on a saved suite: no simulator, no equilibrium search.
  from dlom_jax.control import benchmark

  def no_sim(*args, **kwargs):
    raise AssertionError("the bench read the task file, so it needs no simulator")
  monkeypatch.setattr(benchmark, "arc_inputs", no_sim)
  unrolled = apply_overrides(cfg, ["--control.bench_unrolls=1,2"]).validate()
  lat = benchmark.shape_control(unrolled, tmp_path / "bench", tmp_path / "transformers",
                               tmp_path / "dynamics", tmp_path / "control" / "tasks.npz",
                               episodes=False)
  b = cfg.control.bench_batch_sizes
  assert set(lat["mpc_step_ms"]) == {"hybrid_h3_b1", "hybrid_h3_b1_no_remat",
                                     "hybrid_h3_b1_unroll2", "hybrid_h3_b1_no_remat_unroll2",
                                     *(f"hybrid_h3_b{n}" for n in b if n != 1)}
  assert (tmp_path / "bench" / "shape_control_latency.json").exists()
  # From the command line: the latency alone compiles no MJX program, so XLA keeps its
  # GEMM autotuning there (runs with episodes turn it off for MJX's compile time).
  import os
  import subprocess
  import sys
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  env["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "")
  subprocess.run([sys.executable, "-m", "experiments.shape_control", "--preset=test",
                  f"--workdir={tmp_path / 'cli'}", "--bench-only", "--control.bench_calls=1",
                  "--control.bench_batch_sizes=1", f"--transformers={tmp_path / 'transformers'}",
                  f"--dynamics={tmp_path / 'dynamics'}",
                  f"--tasks={tmp_path / 'control' / 'tasks.npz'}"],
                 check=True, env=env, cwd=Path(__file__).resolve().parent.parent)
  cli_lat = json.loads((tmp_path / "cli" / "shape_control_latency.json").read_text())
  assert "xla_gpu_autotune_level" not in cli_lat["xla_flags"]
  assert set(cli_lat["mpc_step_ms"]) == {"hybrid_h3_b1", "hybrid_h3_b1_no_remat"}
  # results/ keeps each run's files side by side; the report reads that layout too.
  flat = tmp_path / "flat"
  flat.mkdir()
  shutil.copy(tmp_path / "control" / "shape_control.json", flat)
  (flat / "shape_control_other").mkdir()  # another run of the experiment, in its own folder
  shutil.copy(tmp_path / "control" / "shape_control.json", flat / "shape_control_other")
  shutil.copy(tmp_path / "bench" / "shape_control_latency.json",
              flat / "shape_control_latency_other.json")
  # The held-success note names the run's hold, not the hold of the config drawing the report.
  text = report_lib.report(apply_overrides(cfg, ["--control.success_hold_steps=1"]).validate(),
                           flat)
  assert "## Shape control" in text and "![errors](shape_control_errors.png)" in text
  assert f"each of the last {cfg.control.success_hold_steps} control steps" in text
  assert "### Shape control, another run: `shape_control_other/`" in text
  assert "![errors](shape_control_other/shape_control_errors.png)" in text
  assert "### MPC latency, another run: `shape_control_latency_other.json`" in text
  assert "| hybrid_h3_b1_unroll2 |" in text
  assert "## Data" not in text and "data (collect), transformers" in text


def test_a_skipped_stage_runs_again_and_each_stage_records_its_commit(tmp_path, monkeypatch):
  """A stage that did no work (PPO without brax) is not counted as done: the next run tries
  it again. Each done stage keeps the commit that ran it."""
  from dlom_jax import pipeline
  from dlom_jax.utils import provenance
  calls = []

  def stage(name, cfg, workdir, progress):
    calls.append(name)
    return f"{pipeline.SKIPPED}: brax is not installed" if name == "ppo" else None
  monkeypatch.setattr(pipeline, "_run_stage", stage)
  cfg = get_preset("test")
  for _ in range(2):
    record = pipeline.reproduce(cfg, tmp_path, ("tasks", "ppo"), progress=False)
  assert calls == ["tasks", "ppo", "ppo"]
  assert record["done"]["tasks"]["provenance"]["commit"] == provenance()["commit"]


def test_parallel_stages_wait_for_what_they_read():
  from dlom_jax import pipeline
  # Sequential order never runs a stage before one it reads.
  for i, stage in enumerate(pipeline.STAGES):
    assert set(pipeline.DEPENDS[stage]) <= set(pipeline.STAGES[:i]), stage
  assert set(pipeline.DEPENDS) == set(pipeline.STAGES)
  waiting = list(pipeline.STAGES)
  assert pipeline.ready_stages(waiting, []) == ["collect", "equilibria", "tasks"]
  waiting = [s for s in waiting if s not in ("collect", "equilibria", "tasks")]
  # The RL baseline needs only the tasks: it runs beside the data collection.
  assert pipeline.ready_stages(waiting, ["collect"]) == ["ppo"]
  waiting.remove("ppo")
  # The dynamics models, which head the longest path, start first.
  assert pipeline.ready_stages(waiting, []) == ["dynamics", "transformers"]
  assert pipeline.ready_stages(["statics", "prediction", "shape_control", "sweep", "report"],
                               ["transformers"]) == ["prediction"]
  # Stages the run was not asked for are not waited for.
  assert pipeline.ready_stages(["shape_control", "report"], []) == ["shape_control"]


def test_parallel_stages_run_in_processes_and_a_failure_stops_the_rest(tmp_path):
  """Two jobs: the equilibrium dataset is found in a process of its own while the
  prediction stage fails in another (no dynamics models); the failure is recorded, the
  finished stage kept with the run's own command line, and the report, which reads both,
  never starts."""
  from dlom_jax import pipeline
  from dlom_jax.utils import provenance
  cfg = apply_overrides(get_preset("test"), ["--equilibria.source=exact"]).validate()
  with pytest.raises(pipeline.StageError, match="stage 'prediction' failed"):
    pipeline.reproduce(cfg, tmp_path, ("equilibria", "prediction", "report"), jobs=2)
  record = json.loads((tmp_path / "stages.json").read_text())
  assert record["failed"]["stage"] == "prediction" and list(record["done"]) == ["equilibria"]
  assert record["done"]["equilibria"]["wall_s"] > 0 and record["done"]["equilibria"]["jobs"] == 2
  written = json.loads((tmp_path / "equilibria" / "equilibria_test.json").read_text())
  assert written["provenance"]["command"] == provenance()["command"]  # not the worker's
  assert not (tmp_path / "REPORT.md").exists()
  with pytest.raises(ValueError, match="jobs=0"):
    pipeline.reproduce(cfg, tmp_path, ("tasks",), jobs=0)


def test_programs_per_horizon_merge_back_in_the_settings_order(monkeypatch, tmp_path):
  from dlom_jax.control.strategies import Setting
  from dlom_jax.control import benchmark
  calls = []

  def fake_run(env, models, settings, suite, cfg, resume=None, devices=None):
    calls.append(([s.label for s in settings], resume.name))
    n, b, t = len(settings), 2, 4
    tag = np.asarray([s.learning_rate for s in settings])
    way = np.stack([np.full((b, max(x.n_waypoints for x in settings), 1, 2), i) for i in range(n)])
    return ({"rmse": np.broadcast_to(tag[:, None, None], (n, b, t)).copy(), "waypoints": way,
             "unstable": np.zeros((n, b), bool)},
            {"wall_s": 1.0, "episodes": n * b})
  monkeypatch.setattr(benchmark, "run_settings", fake_run)
  settings = [Setting("a", 1.0, 1, 1, 200, 0.0, "sgd"), Setting("b", 2.0, 1, 4, 50, 0.03, "sgd"),
              Setting("c", 3.0, 1, 1, 200, 0.0, "sgd"), Setting("d", 4.0, 1, 2, 50, 0.03, "sgd")]
  out, timing = benchmark.run_by_horizon(None, None, settings, None, None,
                                             tmp_path / "episodes")
  assert calls == [(["b", "d"], "episodes_h50.resume.npz"),
                   (["a", "c"], "episodes_h200.resume.npz")]
  np.testing.assert_array_equal(out["rmse"][:, 0, 0], [1.0, 2.0, 3.0, 4.0])
  assert out["waypoints"].shape == (4, 2, 4, 1, 2)  # padded to the most waypoints
  assert timing["wall_s"] == 2.0 and timing["episodes"] == 8
  calls.clear()  # control.one_program: every setting in one program, the longest horizon's
  out, timing = benchmark.run_by_horizon(None, None, settings, None, None,
                                         tmp_path / "episodes", one_program=True)
  assert calls == [(["a", "b", "c", "d"], "episodes_h200.resume.npz")]
  np.testing.assert_array_equal(out["rmse"][:, 0, 0], [1.0, 2.0, 3.0, 4.0])
  assert list(timing["programs"]) == ["h200"]


def test_sweep_grid_skips_repeats_of_position_only_rows():
  from dlom_jax.control.sweep import grid
  cc = apply_overrides(get_preset("paper"), ["--control.sweep_learning_rates=0.1",
                                             "--control.sweep_grad_steps=2",
                                             "--control.sweep_waypoints=1,4",
                                             "--control.sweep_switch_tols=0.02,0.03",
                                             "--control.sweep_horizons=50"]).control
  labels = [s.label for s in grid(cc)]
  # One waypoint has no switching threshold: one row instead of two.
  assert labels == ["lr=0.1 N=2 W=1 tol=0 H=50", "lr=0.1 N=2 W=4 tol=0.02 H=50",
                    "lr=0.1 N=2 W=4 tol=0.03 H=50"]


def test_rl_row_joins_the_table_whichever_experiment_writes_last():
  from dlom_jax.control.benchmark import PAPER_TABLE, merge_rl_row
  table = {"table": {"hybrid": {}, "rl": {"ours": None}},
           "suites": {"paper": {"strategies": {"hybrid": {"all": {}}}}}}
  ppo = {"table": {"rl": {"ours": {"large": 0.5, "small": 1.0, "rmse_mm": 40.0},
                          "paper": PAPER_TABLE["rl"]}},
         "suites": {"paper": {"all": {"n": 10}}, "extended": {"all": {"n": 100}}}}
  merged = merge_rl_row(table, ppo)
  assert merged["table"]["rl"]["ours"]["large"] == 0.5
  assert merged["table"]["rl"]["source"] == "ppo.json"
  assert set(merged["suites"]["paper"]["strategies"]) == {"hybrid", "rl"}
  assert merged["suites"]["extended"]["strategies"]["rl"] == {"all": {"n": 100}}
  # The report's Table I takes the RL row from ppo.json, not from an older merged-in row
  # (results/shape_control.json keeps the earlier PPO run's).
  from dlom_jax.report import _shape_control_lines
  root = Path(__file__).resolve().parent.parent / "results"
  sc = json.loads((root / "shape_control.json").read_text())
  rl = lambda pp: [x for x in _shape_control_lines(sc, pp, "", root, 25, "## Table I")
                   if x.startswith("| rl |")][:1]  # Table I's row, not the suite's
  assert rl(None) == ["| rl | 87.5% | 100% | 6.0 | 25.0% | 100% | 94.6 |"]
  run = {**ppo, "suites": {}, "provenance": {"command": "python -m experiments.train_ppo",
                                             "commit": "1234567" + "0" * 33, "date": "d",
                                             "device": {"devices": ["NVIDIA H200"]}}}
  assert rl(run) == ["| rl | 50.0% | 100% | 40.0 | 25.0% | 100% | 94.6 |"]
  assert ("The RL row and its extended-suite row: `ppo.json`, `python -m experiments.train_ppo`"
          " · commit `1234567`") in "\n".join(_shape_control_lines(sc, run, "", root, 25, "#"))


def test_named_strategies_map_to_settings_of_the_loop(tmp_path):
  from dlom_jax.config import ConfigError
  from dlom_jax.control import Setting, strategy_setting
  cc = apply_overrides(get_preset("paper"), [
      "--control.strategies=hybrid,p_mpc_short", "--control.learning_rate=0.03"]).validate().control
  assert strategy_setting("hybrid", cc) == Setting("hybrid", 0.03, 2, 4, 50, 0.03, "sgd")
  assert strategy_setting("p_mpc", cc) == Setting("p_mpc", 0.03, 2, 1, 200, 0.0, "sgd")
  # Position-only over Hybrid's 50-step horizon: the sweep's W = 1, H = 50 row.
  assert strategy_setting("p_mpc_short", cc) == Setting("p_mpc_short", 0.03, 2, 1, 50, 0.0, "sgd")
  with pytest.raises(ConfigError, match="'ppo' is not one of"):
    apply_overrides(get_preset("paper"), ["--control.strategies=ppo"]).validate()
  with pytest.raises(ValueError, match="strategy 'ppo'"):
    strategy_setting("ppo", cc)
  # A bench of a strategy that is not run would time nothing and empty the latency file.
  from dlom_jax.control.benchmark import shape_control
  only_p = apply_overrides(get_preset("test"), ["--control.strategies=p_mpc_short",
                                                "--control.bench_strategies=hybrd"]).validate()
  with pytest.raises(ValueError, match=r"bench_strategies=\('hybrd',\): \['hybrd'\] not among"):
    shape_control(only_p, tmp_path)
  assert not (tmp_path / "config.json").exists()
  with pytest.raises(ConfigError, match="control.bench_batch_sizes=.0,.: need at least one"):
    apply_overrides(get_preset("test"), ["--control.bench_batch_sizes=0"]).validate()


def test_runs_of_other_strategies_merge_into_one_table():
  from dlom_jax.control.benchmark import PAPER_TABLE, merge_results
  from dlom_jax.utils import provenance

  def setting(label):
    name, _, solver = label.partition("@")
    opt, _, lr = (solver or "sgd:0.1").partition(":")
    return {"label": label, "strategy": name, "optimizer": opt, "learning_rate": float(lr)}

  def part(labels, n_paper=10, suites=("paper",), named=None):
    named = named or {}
    settings = {k: {**setting(named.get(k, k)), "label": k} for k in labels}
    return {"provenance": {"commit": "x"}, "preset": "paper", "definitions": {},
            "success_hold_steps": 25, "max_tension": 0.0, "models": {}, "control_period_ms": 100,
            "solvers": ["sgd:0.1"], "settings": settings, "timing": {"wall_s": 1},
            "mpc_step_ms": {},
            "suites": {suite: {"n_tasks": n_paper if suite == "paper" else 100, "n_large": 8,
                               "strategies": {k: {"all": {"n": 1}, "from": suite} for k in labels}}
                       for suite in suites},
            "table": ({**{k: {"ours": {"large": 0.5}} for k in labels}, "rl": {"ours": None}}
                      if "paper" in suites else {"rl": {"ours": None}})}
  merged = merge_results([part(["hybrid", "hybrid_exact"]), part(["p_mpc"])],
                         rl={"table": {"rl": {"ours": {"large": 0.9}, "paper": PAPER_TABLE["rl"]}},
                             "suites": {"paper": {"all": {"n": 10}}}})
  assert list(merged["table"]) == ["hybrid", "hybrid_exact", "p_mpc", "rl"]
  assert merged["table"]["rl"]["ours"]["large"] == 0.9
  old = part(["p_mpc"])
  del old["control_period_ms"]
  with pytest.raises(ValueError, match=r"part 1 has no \['control_period_ms'\]"):
    merge_results([part(["hybrid"]), old])
  from dlom_jax.control.benchmark import is_ppo_results, is_shape_control
  assert is_shape_control(part(["hybrid"])) and not is_ppo_results(part(["hybrid"]))
  assert list(merged["suites"]["paper"]["strategies"]) == ["hybrid", "hybrid_exact", "p_mpc", "rl"]
  assert len(merged["provenance"]["parts"]) == 2 and len(merged["timing"]["parts"]) == 2
  assert merged["provenance"]["commit"] == provenance()["commit"]  # the merge's own
  # Every solver on the paper suite, then the extended suite with Adam alone, whose rows
  # are labelled by the strategy's name: matched to the paper part's rows by their settings.
  merged = merge_results([part(["hybrid", "hybrid@adam:0.01"]),
                          part(["hybrid", "p_mpc"], suites=("extended",),
                               named={"hybrid": "hybrid@adam:0.01"})])
  assert list(merged["suites"]["extended"]["strategies"]) == ["hybrid@adam:0.01", "p_mpc"]
  assert list(merged["suites"]["paper"]["strategies"]) == ["hybrid", "hybrid@adam:0.01"]
  assert merged["settings"]["hybrid@adam:0.01"]["optimizer"] == "adam"
  assert list(merged["table"]) == ["hybrid", "hybrid@adam:0.01", "rl"]
  # A label that another part gives to other hyperparameters is renamed by them.
  merged = merge_results([part(["hybrid"]),
                          part(["hybrid"], suites=("extended",),
                               named={"hybrid": "hybrid@adam:1"})])
  assert list(merged["suites"]["extended"]["strategies"]) == ["hybrid@adam:1"]
  assert list(merged["suites"]["paper"]["strategies"]) == ["hybrid"]
  # Two strategies with the same hyperparameters stay two rows; latencies follow the labels.
  a = part(["p_mpc"], suites=("paper",))
  b = part(["p_mpc_short"], suites=("extended",), named={"p_mpc_short": "p_mpc"})
  b["mpc_step_ms"] = {"p_mpc_short_h50_b1": 50.0}
  merged = merge_results([a, b])
  assert list(merged["suites"]["extended"]["strategies"]) == ["p_mpc_short"]
  assert merged["mpc_step_ms"] == {"p_mpc_short_h50_b1": 50.0}
  assert merged["provenance"]["merged"] and "command" in merged["provenance"]
  a, b = part(["hybrid"]), part(["hybrid"], suites=("extended",), named={"hybrid": "hybrid@adam:1"})
  a["mpc_step_ms"], b["mpc_step_ms"] = {"hybrid_h50_b1": 60.0}, {"hybrid_h50_b1": 70.0}
  assert merge_results([a, b])["mpc_step_ms"] == {"hybrid_h50_b1": 60.0,
                                                  "hybrid@adam:1_h50_b1": 70.0}
  with pytest.raises(ValueError, match=r"setting 'hybrid' ran the paper suite in more than one"):
    merge_results([part(["hybrid"]), part(["hybrid"])])
  with pytest.raises(ValueError, match="different paper suites"):
    merge_results([part(["hybrid"]), part(["p_mpc"], n_paper=11)])

  # Same sizes, other tasks: the suites' digests tell them apart; a part from before the
  # digest is checked on its sizes alone, in either order.
  def digested(p, digest):
    p["suites"]["paper"]["digest"] = digest
    return p

  with pytest.raises(ValueError, match="different paper suites"):
    merge_results([digested(part(["hybrid"]), "a"), digested(part(["p_mpc"]), "b")])
  merged = merge_results([digested(part(["hybrid"]), "a"), part(["p_mpc"]),
                          digested(part(["hybrid_exact"]), "a")])
  assert merged["suites"]["paper"]["digest"] == "a"
  assert "digest" in merge_results([part(["p_mpc"]), digested(part(["hybrid"]), "a")])["suites"][
      "paper"]
  # Parts run with another hold on the target are refused; a part from before the field
  # held nowhere.
  held = {**part(["hybrid"]), "hold_tol": 0.005}
  with pytest.raises(ValueError, match="parts differ in hold_tol: 0.0 and 0.005"):
    merge_results([part(["p_mpc"]), held])
  assert merge_results([{**part(["p_mpc"]), "hold_tol": 0.0}, part(["hybrid"])])["hold_tol"] == 0
  # Likewise parts whose MPC took another derivative through the workspace projection.
  through = {**part(["hybrid"]), "projection_gradient": "straight_through"}
  with pytest.raises(ValueError, match="parts differ in projection_gradient: 'exact' and "
                                       "'straight_through'"):
    merge_results([part(["p_mpc"]), through])
  assert merge_results([through, {**part(["p_mpc"]), "projection_gradient": "straight_through"}]
                       )["projection_gradient"] == "straight_through"
  # Episodes of another length or success threshold count success otherwise; a part from
  # before the fields were recorded is merged as it comes.
  long, strict = {**part(["p_mpc"]), "n_steps": 200}, {**part(["hybrid"]), "success_tol": 0.01}
  with pytest.raises(ValueError, match="parts differ in n_steps: 200 and 100"):
    merge_results([long, {**part(["hybrid"]), "n_steps": 100}])
  with pytest.raises(ValueError, match="parts differ in success_tol: 0.02 and 0.01"):
    merge_results([{**part(["p_mpc"]), "success_tol": 0.02}, strict])
  assert merge_results([long, {**part(["hybrid"]), "n_steps": 200}])["n_steps"] == 200
  assert "n_steps" not in merge_results([long, part(["hybrid"])])


def test_a_run_recorded_before_a_config_field_existed_still_resumes(tmp_path):
  from dlom_jax import pipeline
  from dlom_jax.config import get_preset, to_dict

  cfg = get_preset("test")
  old = to_dict(cfg)
  del old["control"]["perturb"]  # a field added after the run was recorded: its default
  (tmp_path / "stages.json").write_text(json.dumps({"config": old, "done": {}}))
  record = pipeline.reproduce(cfg, tmp_path, stages=("report",), progress=False)
  assert "report" in record["done"]
  old["control"]["n_steps"] += 1  # another config is still refused
  (tmp_path / "stages.json").write_text(json.dumps({"config": old, "done": {}}))
  with pytest.raises(pipeline.StageError, match="different config"):
    pipeline.reproduce(cfg, tmp_path, stages=("report",), progress=False)
  old["control"]["no_such_field"] = 1
  (tmp_path / "stages.json").write_text(json.dumps({"config": old, "done": {}}))
  with pytest.raises(pipeline.StageError, match="cannot read"):
    pipeline.reproduce(cfg, tmp_path, stages=("report",), progress=False)


def test_a_small_presets_report_says_what_it_shows_and_what_it_solved(tmp_path):
  from dlom_jax.report import _scope_lines
  report = lambda cfg, workdir: "\n".join(_scope_lines(cfg, workdir))
  cfg = get_preset("quick")
  large = lambda rate: {"large": {"n": 8, "success_rate": rate}}
  results = {"settings": [], "table": {},
             "suites": {"paper": {"strategies": {"p_mpc": large(0.0)}},
                        "extended": {"strategies": {"hybrid": large(0.0), "p_mpc": large(0.125)}}}}
  (tmp_path / "control").mkdir()
  (tmp_path / "control" / "shape_control.json").write_text(json.dumps(results))
  text = report(cfg, tmp_path)
  assert "## What this preset shows" in text and "a rod of 6 capsules" in text
  assert "at most 30 of them" in text  # the quick tasks' travel bound
  assert "Large tasks solved in this run: `p_mpc` 1 of 8 (extended suite)." in text
  results["suites"]["extended"]["strategies"]["p_mpc"] = large(0.0)
  (tmp_path / "control" / "shape_control.json").write_text(json.dumps(results))
  assert "No strategy solved a large task in this run." in report(cfg, tmp_path)
  assert "## What this preset shows" not in report(get_preset("paper"), tmp_path)


def test_the_report_says_which_stages_ran_beside_others(tmp_path):
  from dlom_jax.report import _beside_lines
  assert _beside_lines(tmp_path) == []  # no stage record
  done = {"collect": {"at": "t", "wall_s": 1.0, "jobs": 2},
          "tasks": {"at": "t", "wall_s": 1.0, "jobs": 1},
          "dynamics": {"at": "t", "wall_s": 1.0},  # recorded before jobs was kept
          "report": {"at": "t", "wall_s": 0.0, "jobs": 2}}  # redrawn by every call
  (tmp_path / "stages.json").write_text(json.dumps({"config": {}, "done": done}))
  text = "\n".join(_beside_lines(tmp_path))
  assert "Stages run up to 2 at a time (`--jobs`): collect." in text
  done["collect"]["jobs"] = 1
  (tmp_path / "stages.json").write_text(json.dumps({"config": {}, "done": done}))
  assert _beside_lines(tmp_path) == []
