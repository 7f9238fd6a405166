"""The equilibrium dataset and the P2FT/F2PT trained on it, on the test preset."""

import json

import numpy as np
import pytest

from dlom_jax.config import apply_overrides, get_preset
from dlom_jax.data import DatasetError, load_dataset


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
  from dlom_jax.data.summary import collect_equilibria_and_summarise
  cfg = get_preset("test")
  work = tmp_path_factory.mktemp("equilibria")
  summary = collect_equilibria_and_summarise(cfg, work, progress=False)
  return cfg, work, summary


def test_the_equilibria_are_settled_states_of_the_simulator(collected):
  from dlom_jax.sim import statics
  cfg, work, summary = collected
  ds = load_dataset(work / "equilibria")
  assert ds.kind == "equilibria" and ds.n_trajectories == cfg.equilibria.n_equilibria
  with pytest.raises(DatasetError, match="a dataset of 'equilibria', whose items are single"):
    ds.n_steps  # noqa: B018
  valid = ds.valid_trajectories()
  assert summary["n_valid"] == len(valid) >= cfg.equilibria.n_equilibria // 2
  assert np.all(ds["settled"][valid] & ~ds["unstable"][valid])
  # Each is at rest at its end pose: the static map of its wrench is its shape (the test
  # rod's four 0.25 m capsules settle to about a millimetre within the settle steps).
  exact = np.asarray(statics.keypoints_from_wrench(cfg.sim, ds["wrench"][valid]))
  assert np.median(np.abs(exact - ds["keypoints"][valid]).max(axis=(-1, -2))) < 1e-3
  np.testing.assert_allclose(ds["keypoints"][valid][:, -1], ds["ee_pose"][valid][:, :2], atol=1e-4)
  # The poses are the data policy's: inside the destination annulus, the angle near 2 phi.
  radius = np.linalg.norm(ds["ee_pose"][:, :2], axis=-1)
  assert (radius.min() >= cfg.data.dest_radius_min - 1e-4
          and radius.max() <= cfg.data.dest_radius_max + 1e-4)
  # Pairs share a pose and start from arcs bent differently.
  first = np.nonzero((ds["partner"] >= 0) & (np.arange(ds.n_trajectories) < ds["partner"]))[0]
  assert len(first) == round(cfg.equilibria.shared_pose_fraction * ds.n_trajectories / 2)
  np.testing.assert_allclose(ds["ee_pose"][first], ds["ee_pose"][ds["partner"][first]], atol=1e-5)
  assert np.all(ds["start_bend"][first] != ds["start_bend"][ds["partner"][first]])
  assert summary["split_sizes"] == {k: len(v) for k, v in ds.splits().items()}
  assert (work / "equilibria_test.png").exists()


def test_a_resumed_collection_gives_the_same_equilibria(collected, tmp_path):
  from dlom_jax.data.equilibria import collect_equilibria
  cfg, work, _ = collected
  part = collect_equilibria(cfg, tmp_path / "eq", progress=False, max_chunks=1)
  assert part.chunks_written == 1
  with pytest.raises(DatasetError, match="incomplete"):
    load_dataset(tmp_path / "eq")
  rest = collect_equilibria(cfg, tmp_path / "eq", progress=False)
  assert rest.chunks_resumed == 1 and rest.chunks_written == 1
  a, b = load_dataset(work / "equilibria"), load_dataset(tmp_path / "eq")
  for name in ("keypoints", "wrench", "ee_pose", "settled", "partner", "start_bend"):
    np.testing.assert_array_equal(a[name], b[name], err_msg=name)
  # Another seed is another dataset, refused at the same path.
  other = apply_overrides(cfg, ["--equilibria.seed=3"]).validate()
  with pytest.raises(DatasetError, match="another config or seed"):
    collect_equilibria(other, tmp_path / "eq", progress=False)


def test_the_equilibria_seed_must_differ_from_the_suites_and_ppo():
  from dlom_jax.config import ConfigError
  with pytest.raises(ConfigError, match="equilibria.seed=0: must differ"):
    apply_overrides(get_preset("test"), ["--equilibria.seed=0"]).validate()


def test_a_missing_task_file_is_refused_before_collecting(tmp_path):
  from dlom_jax.control.tasks import TaskError
  from dlom_jax.data.summary import collect_equilibria_and_summarise
  with pytest.raises(TaskError, match="none.npz: no such task file"):
    collect_equilibria_and_summarise(get_preset("test"), tmp_path, tasks_path=tmp_path / "none.npz",
                                     progress=False)
  assert not (tmp_path / "equilibria").exists()


def test_static_models_train_and_are_measured_on_each_set(collected, tmp_path):
  from dlom_jax.control.benchmark import load_pair
  from dlom_jax.models import load_model
  from dlom_jax.train.static import equilibrium_pairs, train_static
  from dlom_jax.train.trainer import CheckpointError
  cfg, work, _ = collected
  # A bad comparison directory is named before the training it would otherwise follow.
  with pytest.raises(CheckpointError, match="none/p2ft: no card.json"):
    train_static(cfg, tmp_path / "bad", work / "equilibria", moving_models=tmp_path / "none",
                 progress=False)
  assert not (tmp_path / "bad" / "p2ft").exists()
  # Another rod's equilibria are refused before any training, the field named.
  stiffer = apply_overrides(cfg, ["--sim.young_modulus=4e7"]).validate()
  with pytest.raises(DatasetError, match="equilibria of another rod than this run's .first "
                     "difference, dataset vs ours: sim.young_modulus: "):
    train_static(stiffer, tmp_path / "stiffer", work / "equilibria", progress=False)
  assert not (tmp_path / "stiffer" / "p2ft").exists()
  # A dataset written before a sim field existed reads it as today's default, not as
  # another rod: its manifest without the field gets past the rod check (to the bad
  # comparison directory named after it).
  import dataclasses
  import shutil
  from dlom_jax.config import SimConfig
  old = tmp_path / "old_equilibria"
  shutil.copytree(work / "equilibria", old)
  manifest = json.loads((old / "manifest.json").read_text())
  field = next(f.name for f in dataclasses.fields(SimConfig)
               if getattr(cfg.sim, f.name) == f.default and f.name in manifest["config"]["sim"])
  del manifest["config"]["sim"][field]
  (old / "manifest.json").write_text(json.dumps(manifest))
  with pytest.raises(CheckpointError, match="none/p2ft: no card.json"):
    train_static(cfg, tmp_path / "old", old, moving_models=tmp_path / "none", progress=False)
  results = train_static(cfg, tmp_path, work / "equilibria", progress=False)
  assert set(results["models"]) == {"p2ft_static", "f2pt_static", "f2pt_static_wide",
                                    "p2ft_exact", "f2pt_exact"}
  ds = load_dataset(work / "equilibria")
  kp, wr = equilibrium_pairs(ds, ds.splits()["test"])
  f2pt, f_params = load_model(tmp_path / "f2pt")
  assert f2pt.trained_on == "equilibria"
  pred = np.asarray(f2pt.predict(f_params, wr))
  err = np.linalg.norm((pred - kp).reshape(len(kp), -1, 2), axis=-1).mean()
  held = results["models"]["f2pt_static"]["heldout_equilibria"]
  assert held["keypoint_error_mm"] == pytest.approx(1e3 * err, rel=1e-4)
  # The exact map is the reference the learned ones are measured against.
  assert results["models"]["f2pt_exact"]["heldout_equilibria"]["keypoint_error_mm"] < 2.0
  # The static planner's pair loads from there, and refuses the moving-data kind.
  pair = load_pair(tmp_path, "equilibria", sim=cfg.sim)
  assert pair.f2pt.trained_on == "equilibria"
  with pytest.raises(CheckpointError, match="another rod .*sim.young_modulus: "):
    load_pair(tmp_path, "equilibria", sim=stiffer.sim)
  with pytest.raises(CheckpointError, match="trained on equilibria data; this planner needs "
                     "one trained on moving"):
    load_pair(tmp_path)
  # A wrench far outside the training range is refused, not extrapolated.
  with pytest.raises(ValueError, match="outside the trained range"):
    f2pt.predict(f_params, wr[0] * 100)
  with pytest.raises(DatasetError, match="a dataset of trajectories"):
    from dlom_jax.data import collect
    collect(cfg, tmp_path / "traj", progress=False)
    train_static(cfg, tmp_path / "again", tmp_path / "traj", progress=False)
  saved = json.loads((tmp_path / "transformers_static.json").read_text())
  assert saved["models"]["p2ft_static"]["heldout_equilibria"]["mae"] == results["models"][
      "p2ft_static"]["heldout_equilibria"]["mae"]
