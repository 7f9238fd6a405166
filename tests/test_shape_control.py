"""The shape-control experiments run end to end on the test preset."""

import json

import numpy as np

from dlom_jax.config import apply_overrides, get_preset


def test_shape_control_and_sweep_run_end_to_end(tmp_path):
  from experiments import shape_control, sweep_mpc, train_dynamics, train_transformers
  cfg = apply_overrides(get_preset("test"), [
      "--transformers.models=p2ft,f2pt", "--transformers.train.steps=50",
      "--transformers.train.eval_every=50", "--dynamics.models=ea_pe_gat",
      "--dynamics.train.steps=50"]).validate()
  data = tmp_path / "dataset"
  train_transformers.train_and_evaluate(cfg, tmp_path / "transformers", data, progress=False)
  train_dynamics.train_all(cfg, tmp_path / "dynamics", data, progress=False)
  results = shape_control.evaluate(cfg, tmp_path / "sc", tmp_path / "transformers",
                                   tmp_path / "dynamics")
  tc = cfg.control.tasks
  for name in ("hybrid", "p_mpc"):
    paper = results["suites"]["paper"]["strategies"][name]
    assert paper["all"]["n"] == tc.n_large + tc.n_small
    assert len(paper["tasks"]) == tc.n_large + tc.n_small
    assert 0.0 <= paper["all"]["success_rate"] <= 1.0
    assert results["suites"]["extended"]["strategies"][name]["all"]["n"] == tc.n_extended
    assert results["table"][name]["paper"] is not None
  assert results["mpc_step_ms"]["hybrid_h3_b1"] > 0
  for f in ("shape_control.json", "shape_control_errors.png", "shape_control_snapshots.png",
            "tasks.npz", "config.json"):
    assert (tmp_path / "sc" / f).exists(), f
  assert not (tmp_path / "sc" / "episodes.resume.npz").exists()  # removed once done
  json.loads((tmp_path / "sc" / "shape_control.json").read_text())

  sweep = sweep_mpc.sweep(cfg, tmp_path / "sc", tmp_path / "transformers", tmp_path / "dynamics")
  assert sweep["n_settings"] == len(sweep_mpc.grid(cfg.control)) == len(sweep["rows"])
  rates = [r["summary"]["all"]["success_rate"] for r in sweep["rows"]]
  assert rates == sorted(rates, reverse=True)
  assert (tmp_path / "sc" / "sweep_mpc.md").read_text().count("\n") == 2 + len(sweep["rows"])
  assert np.isfinite(sweep["timing"]["wall_s"])


def test_sweep_grid_skips_repeats_of_position_only_rows():
  from experiments.sweep_mpc import grid
  cc = apply_overrides(get_preset("paper"), ["--control.sweep_learning_rates=0.1",
                                             "--control.sweep_grad_steps=2",
                                             "--control.sweep_waypoints=1,4",
                                             "--control.sweep_switch_tols=0.02,0.03",
                                             "--control.sweep_horizons=50"]).control
  labels = [s.label for s in grid(cc)]
  # One waypoint has no switching threshold: one row instead of two.
  assert labels == ["lr=0.1 N=2 W=1 tol=0 H=50", "lr=0.1 N=2 W=4 tol=0.02 H=50",
                    "lr=0.1 N=2 W=4 tol=0.03 H=50"]
