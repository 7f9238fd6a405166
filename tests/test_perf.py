"""The speed bench's figures: each form timed by its own closed-loop run, the compile told
from the steady steps, the demo's time from its stage record (no compile: the closed loop
and the collection are stood in for)."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from dlom_jax.control import perf
from dlom_jax.control.tasks import TaskSuite

PRETRAINED = Path(__file__).resolve().parent.parent / "pretrained" / "test" / "dynamics"

COMPILE_S, DATASET = 7.0, {"total_s": 50.0, "compile_s": 3.0, "trajectories": 1, "steps": 1}


def _suite(name: str, n: int) -> TaskSuite:
  z = lambda *shape: np.zeros((n,) + shape, np.float32)
  return TaskSuite(name, z(6), z(6), z(3), z(5, 2), z(3), z(5, 2), z(3), z(3),
                   np.ones(n, bool), z())


@pytest.fixture
def runs(monkeypatch):
  """Stands in for the closed loop: a step costs 1 ms per task, twice that rematerialised,
  less with each unroll; the first segment adds the compile."""
  calls = []

  def run_settings(env, models, settings, suite, cfg, resume=None, devices=None):
    cc = cfg.control
    calls.append({"tasks": len(suite), "remat": cc.remat, "unroll": cc.unroll,
                  "n_steps": cc.n_steps, "strategy": settings[0].label})
    step = 1e-3 * len(suite) * (2 if cc.remat else 1) / cc.unroll
    n_seg = cc.n_steps // cc.segment_steps
    seg = step * cc.segment_steps
    # run_settings' own steady figure: the median segment after the first, per step.
    return {}, {"segment_s": [[COMPILE_S + seg] + [seg] * (n_seg - 1)],
                "segment_steps": cc.segment_steps,
                "ms_per_control_step": 1e3 * step if n_seg > 1 else None}

  monkeypatch.setattr(perf, "run_settings", run_settings)
  monkeypatch.setattr(perf, "paper_dataset_cold", lambda cfg: dict(DATASET))
  monkeypatch.setattr(perf, "solve_flops", lambda models, suite, horizon, steps, ws: {
      "flops": 1e6 * horizon * steps})
  return calls


def _record(path, stages):
  path.write_text(json.dumps({"config": {}, "done": stages}))
  return path


def test_each_form_is_timed_by_its_own_run_and_the_compile_is_told_apart(
    runs, test_cfg, tmp_path):
  cfg = dataclasses.replace(test_cfg, control=dataclasses.replace(test_cfg.control, unroll=2))
  suites = {"paper": _suite("paper", 3), "extended": _suite("extended", 4)}
  before = _record(tmp_path / "before.json", {
      "a": {"at": "2026-12-15T10:00:10+00:00", "wall_s": 10.0},
      "b": {"at": "2026-12-15T10:05:00+00:00", "wall_s": 200.0},
      "report": {"at": "2026-12-15T18:00:00+00:00", "wall_s": 0.0}})  # a later redraw
  after = _record(tmp_path / "after.json", {
      "a": {"at": "2026-12-15T11:00:30+00:00", "wall_s": 30.0}})
  out = perf.perf(cfg, None, suites, tmp_path, str(before), str(after))
  steps = cfg.control.segment_steps * cfg.bench.perf_segments
  # One task before (rematerialised, not unrolled) and after (activations kept, the config's
  # unroll); the batch of all 7 tasks in both forms, which differ here.
  assert runs == [
      {"tasks": 1, "remat": True, "unroll": 1, "n_steps": steps, "strategy": "hybrid"},
      {"tasks": 1, "remat": False, "unroll": 2, "n_steps": steps, "strategy": "hybrid"},
      {"tasks": 7, "remat": True, "unroll": 1, "n_steps": steps, "strategy": "hybrid"},
      {"tasks": 7, "remat": True, "unroll": 2, "n_steps": steps, "strategy": "hybrid"}]
  b, a = out["before"], out["after"]
  assert b["closed_loop_ms_per_step_one_task"] == pytest.approx(2.0)
  assert a["closed_loop_ms_per_step_one_task"] == pytest.approx(0.5)
  assert b["closed_loop_s_per_step_table1_hybrid"] == pytest.approx(0.014)
  assert a["closed_loop_s_per_step_table1_hybrid"] == pytest.approx(0.007)
  assert out["runs"]["one_task_before"]["compile_s"] == pytest.approx(COMPILE_S)
  assert b["mjx_compile_s_max"] == a["mjx_compile_s_max"] == pytest.approx(COMPILE_S)
  assert b["paper_dataset_cold_s"] == a["paper_dataset_cold_s"] == DATASET["total_s"]
  # The span of each record: from the earliest start (10:00:00) to the last end.
  assert b["demo_cpu_s"] == pytest.approx(300.0) and a["demo_cpu_s"] == pytest.approx(30.0)
  assert not out["same_program"]["closed_loop_s_per_step_table1_hybrid"]
  # The solve's FLOPs over each form's one-task step (on a CPU, no datasheet peak).
  f = out["runs"]["solve_flops"]
  expected = 1e6 * cfg.control.steps_per_waypoint * cfg.control.grad_steps
  assert f["achieved_flop_per_s_before"] == pytest.approx(expected / 2e-3)
  assert f["achieved_flop_per_s_after"] == pytest.approx(expected / 0.5e-3)
  assert f["peak_flop_per_s"] is None
  saved = json.loads((tmp_path / "perf.json").read_text())
  assert set(saved["before"]) == set(saved["after"]) == set(perf.KEYS)
  assert saved["not_measured"] == []
  table = (tmp_path / "perf.md").read_text()
  assert "| `closed_loop_ms_per_step_one_task` | 2 | 0.5 | 0.25 |" in table
  assert "| `demo_cpu_s` | 300 | 30 | 0.10 |" in table
  assert "Not measured" not in table

  # A run cut off before its batch's after form and the dataset: the command fills in what
  # was measured from its perf.json, and leaves the rest None.
  from experiments import bench_perf
  cut = tmp_path / "cut" / "perf.json"
  cut.parent.mkdir()
  for r in ("table1_after", "dataset"):
    del saved["runs"][r]
  cut.write_text(json.dumps({**saved, "before": {}, "after": {}, "not_measured": [],
                             "demo_records": {}}))
  bench_perf.main(["--summarise", str(cut), "--demo-after", str(after)])
  got = json.loads(cut.read_text())
  assert got["not_measured"] == ["table1_after", "dataset"]
  assert got["before"]["closed_loop_s_per_step_table1_hybrid"] == pytest.approx(0.014)
  assert got["after"]["closed_loop_s_per_step_table1_hybrid"] is None
  assert got["after"]["closed_loop_ms_per_step_one_task"] == pytest.approx(0.5)
  assert got["before"]["paper_dataset_cold_s"] is None
  assert got["before"]["demo_cpu_s"] is None and got["after"]["demo_cpu_s"] == pytest.approx(30)
  assert got["provenance"] == saved["provenance"]  # the figures stay the run's
  assert set(got["summarised"]) == {"command", "commit", "date"}
  table = (cut.parent / "perf.md").read_text()
  assert "| `closed_loop_s_per_step_table1_hybrid` | 0.014 | – | – |" in table
  assert "Not measured in this run" in table and "`dataset`" in table
  # Called again without the records, it reads the ones named before.
  bench_perf.main(["--summarise", str(cut)])
  assert json.loads(cut.read_text())["after"]["demo_cpu_s"] == pytest.approx(30)
  with pytest.raises(SystemExit, match="not a perf.json"):
    bench_perf.main(["--summarise", str(before)])
  # The reproduction report repeats the figures beside the other results.
  from dlom_jax.report import report
  text = report(test_cfg, cut.parent)
  assert "## Where users wait (speed bench)" in text and "were added up from" in text
  assert "| `closed_loop_s_per_step_table1_hybrid` | 0.014 | – | – |" in text


def test_a_batch_form_unchanged_is_timed_once_and_said_so(runs, test_cfg, tmp_path):
  out = perf.perf(test_cfg, None, {"paper": _suite("paper", 2)}, tmp_path)
  assert [r["tasks"] for r in runs] == [1, 1, 2]
  assert out["same_program"]["closed_loop_s_per_step_table1_hybrid"]
  assert (out["before"]["closed_loop_s_per_step_table1_hybrid"]
          == out["after"]["closed_loop_s_per_step_table1_hybrid"])
  assert out["before"]["demo_cpu_s"] is None
  assert out["not_measured"] == []  # the batch's after form is the before form's program
  assert "| `closed_loop_s_per_step_table1_hybrid` (one program) |" in (
      tmp_path / "perf.md").read_text()


def test_a_stage_record_without_wall_times_or_too_few_segments_is_refused(tmp_path):
  old = _record(tmp_path / "old.json", {"a": {"at": "2026-12-15T10:00:10+00:00"}})
  with pytest.raises(ValueError, match="old.json: stage 'a' lacks its at or wall_s"):
    perf.demo_seconds(old)
  with pytest.raises(ValueError, match="ran 1 segment"):
    perf._segment_figures({"segment_s": [[3.0]], "segment_steps": 3,
                           "ms_per_control_step": None})


def test_the_solves_flop_count_is_the_unrolled_rollouts(test_cfg):
  """The count at a horizon, extrapolated from 1 and 2 steps, is XLA's count of the whole
  unrolled rollout's gradient; it grows with the horizon and the gradient steps."""
  from dlom_jax.control import Models
  from dlom_jax.models import dynamics
  from dlom_jax.sim.env import Workspace
  model, params = dynamics.load_model(PRETRAINED / "ea_pe_gat")
  models = Models(model, params, None, None, None, None)
  k = test_cfg.sim.n_keypoints
  suite = _suite("paper", 1)
  suite = dataclasses.replace(suite, start_keypoints=np.stack(
      [np.linspace(0, 0.3, k), np.zeros(k)], -1)[None].astype(np.float32),
      target_keypoints=np.zeros((1, k, 2), np.float32))
  workspace = Workspace.of(test_cfg.sim)  # the closed loop's projection of commands
  got = perf.solve_flops(models, suite, 4, 2, workspace)
  direct = perf.gradient_flops(models, suite, 4, workspace)
  assert direct != perf.gradient_flops(models, suite, 4)
  assert got["per_extra_step"] > 0
  assert got["per_gradient"] == pytest.approx(direct, rel=0.02)
  assert got["flops"] == pytest.approx(2 * direct, rel=0.02)


def test_the_bench_refuses_a_persistent_compile_cache():
  from experiments import bench_perf
  with pytest.raises(SystemExit, match="persistent compile cache is on"):  # the tests' own
    bench_perf.main(["--preset", "test", "--tasks", "tasks.npz"])
