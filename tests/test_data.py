"""Data collection and the dataset: determinism, sharding, splits, windows, corruption."""

import dataclasses
import json
import math
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlom_jax import config as config_lib
from dlom_jax.config import ConfigError
from dlom_jax.data import (DatasetError, DatasetWriter, collect, load_dataset,
                           sample_destination)
from dlom_jax.data.coverage import self_intersects, turning_angle
from dlom_jax.data.dataset import split_indices
from dlom_jax.sim import workspace_radius

# Sharded against unsharded collection: positions (m) and velocities, and the wrench
# relative to its largest value per component.
SHARDED_TOL = 1e-5
SHARDED_WRENCH_RTOL = 1e-3

FIELDS = ("keypoints", "wrench", "ee_pose", "actions", "ee_clipped", "stiffness", "damping",
          "reset_bend", "unstable")


@pytest.fixture(scope="module")
def data_cfg(test_cfg):
  return test_cfg


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory, data_cfg):
  path = tmp_path_factory.mktemp("data") / "ds"
  collect(data_cfg, path, devices=jax.devices()[:1], progress=False)
  return path


@pytest.fixture(scope="module")
def ds(dataset_dir):
  return load_dataset(dataset_dir)


def assert_same_data(a, b):
  for name in FIELDS:
    np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_dataset_contents(ds, data_cfg):
  t, k = data_cfg.data.n_steps, data_cfg.sim.n_keypoints
  n = data_cfg.data.n_trajectories
  assert ds["keypoints"].shape == (n, t + 1, k, 2)
  assert ds["wrench"].shape == (n, t + 1, 3) and ds["ee_pose"].shape == (n, t + 1, 3)
  assert ds["actions"].shape == (n, t, 3)
  assert not ds["unstable"].any()
  assert np.isfinite(ds["keypoints"]).all() and np.isfinite(ds["wrench"]).all()
  meta = ds.manifest
  assert meta["schema_version"] == 1 and meta["seed"] == data_cfg.seed
  assert meta["commit"] and meta["config"]["sim"]["n_capsules"] == data_cfg.sim.n_capsules
  # Trajectories differ: each has its own key.
  assert np.abs(ds["actions"][0] - ds["actions"][1]).max() > 1e-3


def test_a_dataset_with_no_stable_item_says_so(ds):
  torn = dataclasses.replace(ds, arrays={**ds.arrays, "unstable": np.ones_like(ds["unstable"])})
  with pytest.raises(DatasetError, match=rf"none of the {ds.n_trajectories} items of .* stayed "
                                         rf"stable: the simulator went unstable in "
                                         rf"{ds.n_trajectories} of them"):
    torn.splits()
  from dlom_jax.data.coverage import coverage_stats
  with pytest.raises(DatasetError, match="stayed stable"):
    coverage_stats(torn)


def test_actions_are_the_applied_velocities(ds, data_cfg):
  sim = data_cfg.sim
  u_max = np.asarray(sim.u_max)
  assert (np.abs(ds["actions"]) <= u_max * (1 + 1e-5)).all()
  # The recorded action is exactly what moved the end-effector over the control step.
  moved = np.diff(ds["ee_pose"], axis=1) / sim.control_dt
  np.testing.assert_allclose(moved, ds["actions"], atol=1e-4)
  assert (np.hypot(ds["ee_pose"][..., 0], ds["ee_pose"][..., 1])
          <= workspace_radius(sim) + 1e-5).all()
  np.testing.assert_allclose(np.abs(ds["ee_pose"][:, 0, 2]), np.abs(ds["reset_bend"]), atol=1e-6)


def test_destinations_stay_in_the_described_workspace(env, data_cfg):
  cfg = data_cfg.data
  keys = jax.random.split(jax.random.PRNGKey(0), 2000)
  dest = np.asarray(jax.jit(jax.vmap(lambda k: sample_destination(k, cfg, env)))(keys))
  radius = np.hypot(dest[:, 0], dest[:, 1]) / env.cfg.length
  assert radius.min() >= cfg.dest_radius_min - 1e-6 and radius.max() <= cfg.dest_radius_max + 1e-6
  phi = np.arctan2(dest[:, 1], dest[:, 0])
  assert np.abs(phi).max() <= cfg.dest_polar_max + 1e-6
  assert np.abs(dest[:, 2]).max() <= env.cfg.max_ee_angle + 1e-6
  unclipped = np.abs(2 * phi) < env.cfg.max_ee_angle - cfg.dest_angle_dev
  assert (np.abs(dest[unclipped, 2] - 2 * phi[unclipped]) <= cfg.dest_angle_dev + 1e-5).all()
  # The sampler spans its ranges rather than sitting in one corner.
  assert radius.max() - radius.min() > 0.8 * (cfg.dest_radius_max - cfg.dest_radius_min)


def test_same_seed_same_dataset_and_sharding_changes_nothing(tmp_path, ds, data_cfg):
  devices = jax.devices()
  assert len(devices) >= 2, "conftest asks for two CPU devices"
  again = tmp_path / "again"
  stats = collect(data_cfg, again, devices=devices[:1], progress=False)
  assert stats.chunks_written == 3
  assert_same_data(load_dataset(again).arrays, ds.arrays)

  sharded = tmp_path / "sharded"
  stats = collect(data_cfg, sharded, devices=devices[:2], progress=False)
  assert stats.n_devices == 2
  other = load_dataset(sharded)
  # Two devices run batches of 2 instead of 4, which XLA vectorises differently, so
  # float32 round-off differs; the wrench (from the constraint solve) is the most
  # sensitive. Everything else agrees to round-off.
  for name in ("keypoints", "ee_pose", "actions"):
    np.testing.assert_allclose(other[name], ds[name], atol=SHARDED_TOL, rtol=0, err_msg=name)
  scale = np.abs(ds["wrench"]).max(axis=(0, 1))
  assert (np.abs(other["wrench"] - ds["wrench"]).max(axis=(0, 1))
          <= SHARDED_WRENCH_RTOL * scale).all()
  for name in ("ee_clipped", "stiffness", "damping", "reset_bend", "unstable"):
    np.testing.assert_array_equal(other[name], ds[name], err_msg=name)

  reseeded = tmp_path / "seed1"
  collect(dataclasses.replace(data_cfg, seed=1), reseeded, devices=devices[:1], progress=False)
  assert np.abs(load_dataset(reseeded)["actions"] - ds["actions"]).max() > 1e-3


def test_interrupted_collection_resumes(tmp_path, ds, data_cfg):
  path = tmp_path / "partial"
  collect(data_cfg, path, devices=jax.devices()[:1], progress=False, max_chunks=1)
  with pytest.raises(DatasetError, match="incomplete"):
    load_dataset(path)
  stats = collect(data_cfg, path, devices=jax.devices()[:1], progress=False)
  assert stats.chunks_resumed == 1 and stats.chunks_written == 2
  assert_same_data(load_dataset(path).arrays, ds.arrays)
  # A complete dataset is left alone.
  assert collect(data_cfg, path, progress=False).chunks_written == 0


def test_a_named_dataset_path_that_holds_none_is_refused(tmp_path, dataset_dir, data_cfg):
  from dlom_jax.data import open_dataset
  with pytest.raises(DatasetError, match="typo: no dataset there"):
    open_dataset(data_cfg, tmp_path / "typo")
  assert not (tmp_path / "typo").exists()  # nothing was collected in its place
  assert open_dataset(data_cfg, dataset_dir).n_trajectories == data_cfg.data.n_trajectories
  other = config_lib.apply_overrides(data_cfg, ["--sim.joint_damping=0.07"])
  with pytest.raises(DatasetError, match=r"another sim/data config or seed than this run's "
                                         r"\(sim.joint_damping: 0.05 vs 0.07\)"):
    open_dataset(other, dataset_dir)
  # Nor does a training run refused for it rewrite the config.json of the models already
  # in its directory, from which their rod is read back (benchmark.check_model_rod).
  from dlom_jax.train import dynamics as train_dynamics, representation as train_representation
  for train, name in ((train_representation.train_and_evaluate, "transformers"),
                      (train_dynamics.train_all, "dynamics")):
    kept = tmp_path / name
    kept.mkdir()
    (kept / "config.json").write_text("{}")
    with pytest.raises(DatasetError, match="another sim/data config"):
      train(other, kept, dataset_dir, progress=False)
    assert (kept / "config.json").read_text() == "{}"


def test_existing_dataset_of_another_config_is_not_overwritten(dataset_dir, data_cfg):
  with pytest.raises(DatasetError, match="another config or seed"):
    DatasetWriter(dataset_dir, dataclasses.replace(data_cfg, seed=7))


def test_a_chunk_that_does_not_follow_on_is_refused(tmp_path, data_cfg):
  """A chunk must start where the written ones end: a gap would pass every checksum and
  fail only at load time, after the collection."""
  from dlom_jax.data.dataset import field_specs
  writer = DatasetWriter(tmp_path / "ds", data_cfg)
  arrays = {k: np.zeros((2,) + shape, dtype) for k, (shape, dtype) in field_specs(data_cfg).items()}
  writer.write_chunk(0, 0, arrays)
  with pytest.raises(DatasetError, match="chunk 1 starts at item 3, but 2 are written"):
    writer.write_chunk(1, 3, arrays)


def test_splits_are_disjoint_and_stats_use_train_only(ds, data_cfg):
  splits = ds.splits()
  sets = {k: set(v.tolist()) for k, v in splits.items()}
  assert not (sets["train"] & sets["val"]) and not (sets["train"] & sets["test"])
  assert not (sets["val"] & sets["test"])
  assert set.union(*sets.values()) == set(range(data_cfg.data.n_trajectories))
  assert [len(splits[k]) for k in ("train", "val", "test")] == [8, 1, 1]
  assert {k: v.tolist() for k, v in ds.splits().items()} == {
      k: v.tolist() for k, v in splits.items()}  # from the seed
  assert ds.splits(seed=5)["test"].tolist() != splits["test"].tolist() or \
      ds.splits(seed=6)["test"].tolist() != splits["test"].tolist()

  for bad in ((0.8, 0.1), (0.8, 0.3, -0.1), (0.5, 0.1, 0.1), (0.8, float("nan"), 0.1)):
    with pytest.raises(ValueError, match=r"fractions=.*need three non-negative fractions"):
      split_indices(np.arange(10), bad, 0)

  stats = ds.stats(splits["train"])
  train_wrench = ds["wrench"][splits["train"]].reshape(-1, 3)
  np.testing.assert_allclose(stats["wrench"].mean, train_wrench.mean(0), rtol=1e-4, atol=1e-9)
  np.testing.assert_allclose(stats["wrench"].std, train_wrench.std(0), rtol=1e-4)
  train_keypoints = ds["keypoints"][splits["train"]].reshape(-1, data_cfg.sim.n_keypoints, 2)
  np.testing.assert_allclose(stats["keypoints"].std[1:], train_keypoints.std(0)[1:], rtol=1e-4)
  all_wrench = ds["wrench"].reshape(-1, 3)
  assert not np.allclose(stats["wrench"].mean, all_wrench.mean(0), rtol=1e-3, atol=0)
  # The clamped keypoint never moves: std 1, so it normalises to zeros, not NaNs.
  assert stats["keypoints"].std.shape == (data_cfg.sim.n_keypoints, 2)
  np.testing.assert_array_equal(stats["keypoints"].std[0], 1.0)
  x = ds["keypoints"][:2]
  np.testing.assert_allclose(stats["keypoints"].denormalize(stats["keypoints"].normalize(x)), x,
                             atol=1e-6)


def test_windows_never_cross_trajectory_boundaries(ds, data_cfg):
  history, horizon = 2, 3
  train = ds.splits()["train"]
  win = ds.windows(train, history, horizon)
  t = data_cfg.data.n_steps
  assert win.shape == (len(train) * (t + 2 - history - horizon), 2)
  assert set(win[:, 0].tolist()) == set(train.tolist())
  assert (win[:, 1] >= 0).all() and (win[:, 1] + history + horizon <= t + 1).all()
  batch = ds.gather(win, history, horizon)
  span = history + horizon
  assert batch["keypoints"].shape == (len(win), span, data_cfg.sim.n_keypoints, 2)
  assert batch["actions"].shape == (len(win), span - 1, 3)
  for i in (0, len(win) // 2, len(win) - 1):
    traj, start = win[i]
    np.testing.assert_array_equal(batch["keypoints"][i], ds["keypoints"][traj, start:start + span])
    np.testing.assert_array_equal(batch["actions"][i],
                                  ds["actions"][traj, start:start + span - 1])
  # The same gather works on device arrays under jit.
  arrays = {k: jnp.asarray(v) for k, v in ds.arrays.items()}
  on_device = jax.jit(lambda a, w: ds.gather.__func__(
      dataclasses.replace(ds, arrays=a), w, history, horizon))(arrays, jnp.asarray(win))
  np.testing.assert_array_equal(np.asarray(on_device["wrench"]), batch["wrench"])
  with pytest.raises(ValueError, match="exceed"):
    ds.windows(train, t, 3)


def _copy(src, dst):
  shutil.copytree(src, dst)
  return dst


def test_corrupt_truncated_and_mismatched_files_rejected(tmp_path, dataset_dir):
  bad = _copy(dataset_dir, tmp_path / "flipped")
  chunk = bad / "chunk_00001.npz"
  raw = bytearray(chunk.read_bytes())
  raw[len(raw) // 2] ^= 0xFF
  chunk.write_bytes(bytes(raw))
  with pytest.raises(DatasetError, match=r"chunk_00001.npz: SHA-256 .* corrupt"):
    load_dataset(bad)

  bad = _copy(dataset_dir, tmp_path / "truncated")
  chunk = bad / "chunk_00002.npz"
  chunk.write_bytes(chunk.read_bytes()[:100])
  with pytest.raises(DatasetError, match="chunk_00002.npz: 100 bytes.*truncated"):
    load_dataset(bad)

  bad = _copy(dataset_dir, tmp_path / "missing")
  (bad / "chunk_00000.npz").unlink()
  with pytest.raises(DatasetError, match="chunk_00000.npz: missing"):
    load_dataset(bad)

  bad = _copy(dataset_dir, tmp_path / "garbled")
  (bad / "manifest.json").write_text('{"format": "dlom_jax.dataset", "sch')
  with pytest.raises(DatasetError, match="corrupt manifest"):
    load_dataset(bad)

  with pytest.raises(DatasetError, match="no manifest.json"):
    load_dataset(tmp_path / "nowhere")

  # A manifest that parses but lacks what the writer puts in it is named, not a KeyError.
  for name, edit in (("no_fields", lambda m: m.pop("fields")),
                     ("no_bytes", lambda m: m["chunks"][1].pop("bytes"))):
    bad = _copy(dataset_dir, tmp_path / name)
    manifest = json.loads((bad / "manifest.json").read_text())
    edit(manifest)
    (bad / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="corrupt manifest, (no fields|chunk entry 1 has no "
                                           "bytes)"):
      load_dataset(bad)


def test_other_schema_version_rejected(tmp_path, dataset_dir):
  bad = _copy(dataset_dir, tmp_path / "v0")
  manifest = json.loads((bad / "manifest.json").read_text())
  manifest["schema_version"] = 0
  (bad / "manifest.json").write_text(json.dumps(manifest))
  with pytest.raises(DatasetError, match="schema version 0, but this dlom_jax reads version 1"):
    load_dataset(bad)


def test_chunk_of_another_dataset_rejected(tmp_path, dataset_dir):
  # A chunk with a valid checksum in the manifest but another dataset's id inside.
  bad = _copy(dataset_dir, tmp_path / "mixed")
  chunk = bad / "chunk_00001.npz"
  with np.load(chunk) as z:
    arrays = {k: z[k] for k in z.files}
  arrays["dataset_id"] = np.array("0123456789abcdef")
  np.savez(chunk, **arrays)
  manifest = json.loads((bad / "manifest.json").read_text())
  import hashlib
  manifest["chunks"][1]["sha256"] = hashlib.sha256(chunk.read_bytes()).hexdigest()
  manifest["chunks"][1]["bytes"] = chunk.stat().st_size
  (bad / "manifest.json").write_text(json.dumps(manifest))
  with pytest.raises(DatasetError, match="belongs to dataset '0123456789abcdef'"):
    load_dataset(bad)


def test_rod_properties_randomised_and_recorded(tmp_path, data_cfg):
  cfg = config_lib.apply_overrides(data_cfg, ["--data.n_trajectories=4",
                                              "--data.stiffness_scale=0.5,2",
                                              "--data.damping_scale=0.5,2"]).validate()
  path = tmp_path / "random_rods"
  collect(cfg, path, devices=jax.devices()[:1], progress=False)
  ds = load_dataset(path)
  k0, c0 = cfg.sim.bending_stiffness, cfg.sim.joint_damping
  assert ((ds["stiffness"] >= 0.5 * k0 * (1 - 1e-5))
          & (ds["stiffness"] <= 2 * k0 * (1 + 1e-5))).all()
  assert ((ds["damping"] >= 0.5 * c0 * (1 - 1e-5)) & (ds["damping"] <= 2 * c0 * (1 + 1e-5))).all()
  assert len(set(ds["stiffness"].tolist())) == 4 and len(set(ds["damping"].tolist())) == 4
  # The reset's moment is the rod's own stiffness times its curvature.
  moment = -ds["stiffness"] * ds["reset_bend"] / cfg.sim.n_capsules
  np.testing.assert_allclose(ds["wrench"][:, 0, 2], moment, rtol=1e-5)


@pytest.mark.parametrize("field,value,needle", [
    ("reset_bend_min", 0.5, "beyond the workspace radius"),
    # The continuous arc's chord is 0.9486 * length here, but the 4-capsule chain's is 0.95.
    ("reset_bend_min", 1.12, "ends 0.95"),
    ("dest_angle_dev", math.inf, "must be finite"),
    ("arrive_tol", -1.0, "must be positive"),
    ("dest_radius_max", 0.99, "1 - sim.workspace_margin"),
    ("split", (0.8, 0.1, 0.2), "sum to 1"),
    ("stiffness_scale", (2.0, 1.0), "0 < lo <= hi"),
])
def test_impossible_data_configs_rejected(test_cfg, field, value, needle):
  cfg = dataclasses.replace(test_cfg, data=dataclasses.replace(test_cfg.data, **{field: value}))
  with pytest.raises(ConfigError, match=needle):
    cfg.validate()


def test_coverage_measures():
  straight = np.stack([np.linspace(0, 1, 11), np.zeros(11)], -1)
  angles = np.linspace(0, np.pi, 11)
  u_shape = np.stack([np.sin(angles), 1 - np.cos(angles)], -1) / np.pi
  np.testing.assert_allclose(turning_angle(straight), 0.0, atol=1e-9)
  np.testing.assert_allclose(turning_angle(u_shape), math.pi, rtol=0.1)
  loop = np.array([[0, 0], [1, 0], [1, 1], [0.5, -0.5]], float)
  assert not self_intersects(straight) and not self_intersects(u_shape)
  assert self_intersects(loop)


def test_the_occlusion_fill_study_scores_every_estimate_on_the_test_frames(dataset_dir, ds):
  from dlom_jax.control.perturbations import occlusion_fill_study
  out = occlusion_fill_study(dataset_dir, 2)
  test = ds.splits()["test"]
  assert out["n_trajectories"] == len(test) and out["n_frames"] == len(test) * ds.n_steps
  assert out["occluded_keypoints"] == [1, 2]  # the middle two of the test preset's five
  assert set(out["all"]) == {"interpolate", "force", "static_map"}
  # Each estimate is scored on the test split's own frames and wrenches, every frame once.
  from dlom_jax.control.perturbations import occlusion_fill_errors
  k = ds.config.sim.n_keypoints
  errors = occlusion_fill_errors(ds.config.sim, ds["keypoints"][test][:, :-1].reshape(-1, k, 2),
                                 ds["wrench"][test][:, :-1].reshape(-1, 3),
                                 np.isin(np.arange(k), [1, 2]))
  for name, e in errors.items():
    assert out["all"][name]["median_mm"] == pytest.approx(float(np.median(e)), rel=1e-6)
    assert out["all"][name]["mean_mm"] == pytest.approx(float(np.mean(e)), rel=1e-6)
  for row in out["by_speed"]:
    assert all(np.isfinite(v["median_mm"]) and v["median_mm"] > 0 for v in row.values()
               if isinstance(v, dict))
  with pytest.raises(ValueError, match="n_occluded=4: hide 1 to 3 of the 5 keypoints"):
    occlusion_fill_study(dataset_dir, 4)
