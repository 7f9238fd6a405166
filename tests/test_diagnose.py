"""What stops a Hybrid episode (dlom_jax.control.diagnose), on the exact map: no MJX."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from dlom_jax.config import get_preset
from dlom_jax.control.diagnose import hybrid_failures, load_planners, waypoint_errors
from dlom_jax.control.strategies import RepresentationPair
from dlom_jax.sim import statics

SIM = get_preset("test").sim


@dataclasses.dataclass
class Suite:  # the fields of a TaskSuite that the diagnosis reads
  start_wrench: np.ndarray
  target_keypoints: np.ndarray
  large: np.ndarray

  def __len__(self):
    return len(self.large)

  def digest(self):
    return "0123456789abcdef"


@dataclasses.dataclass(frozen=True)
class ShiftedF2PT:  # the exact F2PT, every keypoint moved by `shift` metres in y
  shift: float

  def predict(self, params, x):
    kp = statics.keypoints_from_wrench(SIM, x)
    return (kp + jnp.array([0.0, self.shift])).reshape(kp.shape[:-2] + (-1,))


def _suite():
  # Task 0's force-space path stays in the workspace; task 1's leaves it after its first
  # interior waypoint (its target too, which the diagnosis does not check).
  starts = np.array([[0.0, 1e-3, 0.0], [0.0, 1e-3, 0.0]], np.float32)
  ends = np.array([[0.0, 2e-3, 0.0], [0.0, 1e-3, 5e-4]], np.float32)
  targets = np.asarray(statics.keypoints_from_wrench(SIM, jnp.asarray(ends)))
  return Suite(starts, targets, np.array([True, True]))


def _results(hybrid_tasks, reference_tasks, planner="exact"):
  setting = {"optimizer": "adam", "learning_rate": 0.01}
  return {"settings": {"hybrid_exact@adam:0.01": {**setting, "n_waypoints": 4, "planner": planner},
                       "p_mpc_short": {"optimizer": "sgd", "learning_rate": 0.01,
                                       "n_waypoints": 1, "planner": "moving"},
                       "p_mpc_short@adam:0.01": {**setting, "n_waypoints": 1,
                                                 "planner": "moving"}},
          "suites": {"paper": {"n_tasks": 2, "strategies": {
              "hybrid_exact@adam:0.01": {"tasks": hybrid_tasks},
              "p_mpc_short@adam:0.01": {"tasks": reference_tasks},
              "p_mpc_short": {"tasks": [{"success": False}, {"success": False}]}}}}}


def test_waypoints_of_the_exact_map_are_exact_and_a_shifted_map_is_off_by_its_shift():
  planners = load_planners(SIM)
  exact = waypoint_errors(SIM, planners["exact"], _suite(), 4)
  assert np.all(exact["error_mm"] < 1e-3) and exact["infeasible"].tolist() == [0, 2]
  assert not exact["outside_range"].any()
  shifted = RepresentationPair(planners["exact"].p2ft, None, ShiftedF2PT(0.005), None)
  np.testing.assert_allclose(waypoint_errors(SIM, shifted, _suite(), 4)["error_mm"], 5.0, rtol=1e-3)
  with pytest.raises(ValueError, match="n_waypoints=1"):
    waypoint_errors(SIM, planners["exact"], _suite(), 1)


def test_failures_are_told_apart_by_the_plans_own_prediction_and_the_reference():
  hybrid = [{"large": True, "success": False, "final_rmse_mm": 50.0, "plan_rmse_mm": 40.0},
            {"large": True, "success": False, "final_rmse_mm": 50.0, "plan_rmse_mm": 10.0}]
  reference = [{"success": True}, {"success": False}]
  out = hybrid_failures(_results(hybrid, reference), {"paper": _suite()}, SIM, load_planners(SIM))
  row = out["suites"]["paper"]["hybrid_exact@adam:0.01"]
  assert row["reference"] == "p_mpc_short@adam:0.01"  # the same solver, not the SGD row
  assert [t["cause"] for t in row["tasks"]] == ["plan", "model"]
  assert [t["reference_success"] for t in row["tasks"]] == [True, False]
  assert (row["failed_large"], row["cause_plan"], row["cause_model"], row["reference_solved"],
          row["with_infeasible_waypoint"]) == (2, 1, 1, 1, 1)
  assert row["infeasible_path_tasks"] == [1]  # task 1's path has 2 infeasible waypoints
  # A success is no failure, but its path is still listed.
  hybrid[1] = {**hybrid[1], "success": True}
  row = hybrid_failures(_results(hybrid, reference), {"paper": _suite()}, SIM,
                        load_planners(SIM))["suites"]["paper"]["hybrid_exact@adam:0.01"]
  assert [t["task"] for t in row["tasks"]] == [0]
  assert row["infeasible_path_tasks"] == [1] and "fell_back" not in row


def test_bad_input_is_named():
  tasks = [{"large": True, "success": False, "final_rmse_mm": 1.0, "plan_rmse_mm": 1.0}] * 2
  with pytest.raises(ValueError, match=r"planners \['static'\]"):
    hybrid_failures(_results(tasks, tasks, planner="static"), {"paper": _suite()}, SIM,
                    load_planners(SIM))
  with pytest.raises(ValueError, match="lacks"):
    hybrid_failures(_results(tasks, tasks), {"extended": _suite()}, SIM, load_planners(SIM))
  small = dataclasses.replace(_suite(), large=np.array([True]))
  with pytest.raises(ValueError, match="has 1 tasks, the results 2"):
    hybrid_failures(_results(tasks, tasks), {"paper": small}, SIM, load_planners(SIM))
  # As many tasks, but not the ones the results ran: refused by their digest.
  other = _results(tasks, tasks)
  other["suites"]["paper"]["digest"] = "fedcba9876543210"
  with pytest.raises(ValueError, match="paper suite is not the one the results ran .digest "
                                       "0123456789abcdef, the results' fedcba9876543210"):
    hybrid_failures(other, {"paper": _suite()}, SIM, load_planners(SIM))
  other["suites"]["paper"]["digest"] = "0123456789abcdef"
  hybrid_failures(other, {"paper": _suite()}, SIM, load_planners(SIM))


def test_the_report_names_each_part_of_a_merged_run_and_the_causes():
  from dlom_jax.report import _failure_lines, _prov

  part = {"command": "python -m experiments.shape_control --control.suites=paper",
          "commit": "abcdef0123", "device": {"devices": ["H100"]}, "date": "d1"}
  merged = {"provenance": {"merged": True, "command": "python -m experiments.merge_shape_control",
                           "date": "d2", "parts": [part, {**part, "commit": "1234567890"}]}}
  line = _prov(merged)
  assert "merge_shape_control" in line and "`abcdef0`" in line and "`1234567`" in line
  hybrid = [{"large": True, "success": False, "final_rmse_mm": 50.0, "plan_rmse_mm": 40.0}] * 2
  diag = hybrid_failures(_results(hybrid, [{"success": True}] * 2), {"paper": _suite()}, SIM,
                         load_planners(SIM))
  assert ("| paper | hybrid_exact@adam:0.01 | 2 of 2 | 2 | 0 | 1 | 0 | 2 |"
          in _failure_lines(diag, ""))


def test_the_diagnosis_loads_the_models_the_run_planned_with():
  from dlom_jax.control.diagnose import model_dirs
  run = {"models": {"transformers": "run/moving", "static_transformers": "run/static"}}
  assert model_dirs(run, default_transformers="preset") == ("run/moving", "run/static")
  assert model_dirs(run, "mine", None, "preset") == ("mine", "run/static")  # named wins
  assert model_dirs({}, default_transformers="preset") == ("preset", None)
