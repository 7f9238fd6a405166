"""The multi-device scaling benchmark runs end to end on two forced host CPU devices."""

import json
import math

import jax
import numpy as np
import pytest

from dlom_jax.config import apply_overrides, get_preset
from dlom_jax.control import tasks

# The models of test_shape_control's pipeline on the same dataset: XLA's persistent
# cache then serves the collection and training programs to both tests.
TRAINED = ["--transformers.models=p2ft,f2pt", "--transformers.train.steps=50",
           "--transformers.train.eval_every=50", "--dynamics.models=ea_pe_gat",
           "--dynamics.train.steps=50"]
# Training chunks of 50 steps: on one device, the same program as the fixture's training.
BENCH = ["--bench.scaling_data_factor=2", "--bench.scaling_train_steps=50"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory, env):
  """The test preset's dataset, P2FT, F2PT and EA-PE-GAT as the pipeline makes them, and a
  task file."""
  from dlom_jax.data import collect, load_dataset
  from dlom_jax.train import dynamics as train_dynamics, representation as train_transformers
  cfg = apply_overrides(get_preset("test"), TRAINED).validate()
  root = tmp_path_factory.mktemp("scaling")
  collect(cfg, root / "dataset", progress=False)  # on both devices, as the pipeline does
  train_transformers.train_and_evaluate(cfg, root / "transformers", root / "dataset",
                                        progress=False)
  train_dynamics.train_all(cfg, root / "dynamics", root / "dataset", progress=False)
  tasks.save_suites(root / "tasks.npz", {"paper": arc_suite(env, load_dataset(root / "dataset"))},
                    cfg)
  return root


def arc_suite(env, ds, bends=(1.5, -2.0, 2.5)) -> tasks.TaskSuite:
  """Tasks from settled arcs to the last shapes of the first trajectories: drawing
  equilibria (``make_suites``) would cost a compile, and only the timing matters here."""
  s = jax.tree_util.tree_map(lambda *x: np.stack(x),
                             *[env.reset(bend=b, forward=False) for b in bends])
  n = len(bends)
  target = ds["keypoints"][:n, -1]
  rmse = np.sqrt(np.mean(np.sum((target - s.keypoints) ** 2, axis=-1), axis=-1))
  return tasks.TaskSuite("paper", s.data.qpos, s.data.qvel, s.ee_pose, s.keypoints, s.wrench,
                         target, ds["wrench"][:n, -1], ds["ee_pose"][:n, -1],
                         rmse >= get_preset("test").control.tasks.large_min_rmse,
                         rmse.astype(np.float32))


def test_scaling_benchmark_on_two_devices_and_split_runs(trained, tmp_path):
  from dlom_jax.scaling import PARTS, bench_scaling
  assert len(jax.local_devices()) == 2  # conftest forces two CPU devices
  cfg = apply_overrides(get_preset("test"), TRAINED + BENCH).validate()

  def run(parts=PARTS):
    return bench_scaling(cfg, tmp_path, parts, trained / "transformers", trained / "dynamics",
                         trained / "tasks.npz", trained / "dataset", progress=False)
  run()
  out = json.loads((tmp_path / "scaling.json").read_text())
  assert out["device_counts"] == [1, 2] and len(out["devices"]) == 2
  assert set(out["parts"]) == {"collect", "sweep", "train"}
  for name, part in out["parts"].items():
    runs = part["runs"]
    assert [r["n"] for r in runs] == [1, 2], name
    for r in runs:
      for key in ("wall_s" if name != "train" else "warmup_s", "compile_s", "steady_s",
                  "efficiency"):
        assert math.isfinite(r[key]) and r[key] > 0, (name, r["n"], key, r[key])
    # Efficiency against n = 1 of the same run, from the run's own times and rates.
    if name == "train":
      expected = runs[1]["samples_per_s"] / (2 * runs[0]["samples_per_s"])
    else:
      expected = runs[0]["steady_s"] / runs[1]["steady_s"]
    assert runs[1]["efficiency"] == pytest.approx(expected, rel=1e-9), name
  collect = out["parts"]["collect"]
  assert collect["n_trajectories"] == 2 * get_preset("test").data.n_trajectories
  assert [r["chunk_trajectories"] for r in collect["runs"]] == [4, 8]
  # Each device simulates batches of the same size whatever n, so sharding changes
  # nothing beyond float32 round-off (tests/test_data.py's tolerances).
  diff = collect["runs"][1]["max_diff_vs_1"]
  assert diff["flags_equal"] and diff["keypoints"] <= 1e-5 and diff["wrench_rel"] <= 1e-3, diff
  sweep = out["parts"]["sweep"]
  assert sweep["n_tasks"] % 2 == 0 and sweep["n_tasks"] >= sweep["suite_tasks"]
  # Three segments of the 6-step episode: on two devices the second compiles again.
  assert sweep["segment_steps"] == 2 and [r["segments"] for r in sweep["runs"]] == [3, 3]
  train = out["parts"]["train"]
  assert [r["global_batch"] for r in train["runs"]] == [16, 32]
  assert all(r["steps"] == 50 for r in train["runs"])
  assert (tmp_path / "scaling.png").stat().st_size > 0

  # A run of one part keeps the other parts of the earlier run of the same config.
  run(("train",))
  again = json.loads((tmp_path / "scaling.json").read_text())
  assert set(again["parts"]) == set(out["parts"])
  assert again["parts"]["collect"] == out["parts"]["collect"]
  assert [r["n"] for r in again["parts"]["train"]["runs"]] == [1, 2]
  # Another config's run is refused before anything is written, not replaced part by part.
  other = apply_overrides(cfg, ["--bench.scaling_data_factor=3"]).validate()
  written = (tmp_path / "config.json").read_text()
  with pytest.raises(ValueError, match="scaling.json holds a run of another config .1 "
                                       r"difference\(s\), first: config.bench.scaling_data_f"):
    bench_scaling(other, tmp_path, ("train",), progress=False)
  assert json.loads((tmp_path / "scaling.json").read_text()) == again
  assert (tmp_path / "config.json").read_text() == written
