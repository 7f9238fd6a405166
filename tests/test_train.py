"""Representation transformers and the shared training loop."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlom_jax.config import TrainConfig, TransformersConfig, get_preset
from dlom_jax.data import DatasetError, FieldStats
from dlom_jax.models import build, from_card, load_model
from dlom_jax.train import CheckpointError, fit, learning_rate, read_card, restore_best

N_KEYPOINTS = 5
# A smooth keypoints -> wrench map that a small MLP must learn to this normalised L2 loss.
LOSS_THRESHOLD = 0.05
SMALL = TransformersConfig(
    vit_dim=16, vit_depth=1, vit_heads=2, vit_mlp_dim=32, dit_dim=16, dit_depth=1, dit_heads=2,
    dit_mlp_dim=32, dit_steps=5)


def synthetic(n, seed=0):
  """Keypoints of random arcs and a smooth 'wrench' of them, float32."""
  rng = np.random.default_rng(seed)
  bend = rng.uniform(-2.5, 2.5, n)
  s = np.linspace(0, 1, N_KEYPOINTS)
  angle = bend[:, None] * s[None]
  kp = np.stack([np.cumsum(np.cos(angle), 1), np.cumsum(np.sin(angle), 1)], -1) / N_KEYPOINTS
  kp = kp - kp[:, :1]
  wrench = np.stack([np.sin(bend), 0.5 * np.cos(bend), 0.1 * bend], -1)
  return kp.reshape(n, -1).astype(np.float32), wrench.astype(np.float32)


def stats_of(x):
  std = x.std(0)
  return FieldStats(x.mean(0), np.where(std < 1e-9, 1.0, std).astype(np.float32))


@pytest.fixture(scope="module")
def data():
  x, y = synthetic(4096)
  xv, yv = synthetic(512, seed=1)
  return {"x": x, "y": y}, {"x": xv, "y": yv}, stats_of(x), stats_of(y)


def p2ft(data):
  _, _, kp_stats, w_stats = data
  return build("p2ft", SMALL, kp_stats, w_stats)


TC = TrainConfig(steps=600, batch_size=64, eval_every=150, val_samples=512)


def test_learning_rate_decays_from_1e3_to_1e6():
  lr = learning_rate(TrainConfig(steps=1000))
  np.testing.assert_allclose(float(lr(0)), 1e-3, rtol=1e-6)
  np.testing.assert_allclose(float(lr(999)), 1e-6, rtol=1e-4)


@pytest.fixture(scope="module")
def straight(tmp_path_factory, data):
  """One uninterrupted run of TC, which the resume tests compare against."""
  model = p2ft(data)
  train, val, _, _ = data
  run = tmp_path_factory.mktemp("straight")
  result = fit(model.loss, model.init(jax.random.PRNGKey(0)), train, val, TC, run,
               card=model.card(), progress=False)
  return result, run


def test_tiny_training_run_reaches_loss_threshold(straight, data):
  model = p2ft(data)
  params = model.init(jax.random.PRNGKey(0))
  _, val, _, _ = data
  initial = float(model.loss(params, jax.tree_util.tree_map(jnp.asarray, val),
                             jax.random.PRNGKey(0)))
  result, run = straight
  assert initial > 0.5
  assert result.best_val < LOSS_THRESHOLD, (initial, result.best_val)
  lines = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
  assert [l["step"] for l in lines] == [150, 300, 450, 600]
  assert lines[-1]["lr"] < lines[0]["lr"]


def test_data_parallel_training_takes_the_same_steps(tmp_path, data):
  import dataclasses
  assert len(jax.local_devices()) == 2  # conftest forces two CPU devices
  model = p2ft(data)
  params = model.init(jax.random.PRNGKey(0))
  train, val, _, _ = data
  # Few steps: Adam amplifies float reassociation where gradients are near zero.
  tc = dataclasses.replace(TC, steps=30, eval_every=30)
  one = fit(model.loss, params, train, val, tc, tmp_path / "one", card=model.card(),
            progress=False)
  two = fit(model.loss, params, train, val, dataclasses.replace(tc, data_parallel=True),
            tmp_path / "two", card=model.card(), progress=False)
  for a, b in zip(jax.tree_util.tree_leaves(one.params), jax.tree_util.tree_leaves(two.params)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-3, atol=2e-5)
  np.testing.assert_allclose(one.best_val, two.best_val, rtol=1e-4)
  # The batch is split over both devices, so the gradients are summed across them: the
  # compiled step holds a cross-device reduction, which one device's program does not.
  from dlom_jax.train.trainer import initial_state, train_chunk_program
  arrays = jax.tree_util.tree_map(jnp.asarray, train)

  def compiled(t):
    chunk = train_chunk_program(model.loss, t, len(train["x"]))
    return chunk.lower(initial_state(params, t), arrays, 1).compile().as_text()

  assert "all-reduce" in compiled(dataclasses.replace(tc, data_parallel=True))
  assert "all-reduce" not in compiled(tc)
  with pytest.raises(ValueError, match="multiple of the 2 local devices"):
    fit(model.loss, params, train, val, dataclasses.replace(tc, data_parallel=True, batch_size=63),
        tmp_path / "odd", card=model.card(), progress=False)


def _leaves_equal(a, b):
  la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
  assert len(la) == len(lb)
  for x, y in zip(la, lb):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_interrupted_run_resumes_exactly(tmp_path, data, straight):
  model = p2ft(data)
  params = model.init(jax.random.PRNGKey(0))
  train, val, _, _ = data
  straight, _ = straight
  part = fit(model.loss, params, train, val, TC, tmp_path / "resumed", card=model.card(),
             progress=False, stop_after_evals=2)
  assert int(part.state.step) == 300
  resumed = fit(model.loss, params, train, val, TC, tmp_path / "resumed", card=model.card(),
                progress=False)
  assert resumed.resumed_from == 300
  # Same parameters, optimizer state and best checkpoint as the uninterrupted run.
  _leaves_equal(resumed.state.params, straight.state.params)
  _leaves_equal(resumed.state.opt_state, straight.state.opt_state)
  assert resumed.best_step == straight.best_step
  _leaves_equal(restore_best(tmp_path / "resumed", params), straight.params)
  # The model comes back from its directory alone.
  rebuilt = from_card(read_card(tmp_path / "resumed"))
  x = jnp.asarray(val["x"][:7])
  np.testing.assert_allclose(np.asarray(rebuilt.predict(straight.params, x)),
                             np.asarray(model.predict(straight.params, x)), rtol=1e-6)
  # A finished run is not trained further.
  again = fit(model.loss, params, train, val, TC, tmp_path / "resumed", card=model.card(),
              progress=False)
  assert again.resumed_from == TC.steps
  _leaves_equal(again.state.params, straight.state.params)
  # Another learning rate would splice two runs into one history: refused by name.
  with pytest.raises(CheckpointError, match=r"another training config \(1 difference\(s\), "
                                            r"first: lr_init"):
    fit(model.loss, params, train, val, dataclasses.replace(TC, lr_init=10 * TC.lr_init),
        tmp_path / "resumed", card=model.card(), progress=False)


@pytest.mark.parametrize("n", [64, 1024, 1500, 2048])
def test_eval_is_the_exact_mean_over_any_set_size(n):
  from dlom_jax.train import make_eval
  evaluate = make_eval(lambda params, batch, key: jnp.mean(batch["x"]), batch_size=1024)
  np.testing.assert_allclose(float(evaluate(None, {"x": jnp.arange(n, dtype=jnp.float32)})),
                             (n - 1) / 2, rtol=1e-6)


def test_crash_between_best_and_latest_checkpoint_resumes(tmp_path, data, straight):
  # The best checkpoint of a step is written, then the process dies before the latest.
  model = p2ft(data)
  params = model.init(jax.random.PRNGKey(0))
  train, val, _, _ = data
  straight, _ = straight
  fit(model.loss, params, train, val, TC, tmp_path / "crashed", card=model.card(),
      progress=False, stop_after_evals=2)
  latest = tmp_path / "crashed" / "checkpoints" / "latest"
  import shutil
  for step_dir in latest.iterdir():
    if step_dir.name == "300":
      shutil.rmtree(step_dir)
  resumed = fit(model.loss, params, train, val, TC, tmp_path / "crashed", card=model.card(),
                progress=False)
  assert resumed.resumed_from is None or resumed.resumed_from < 300
  _leaves_equal(resumed.state.params, straight.state.params)
  lines = [json.loads(l) for l in (tmp_path / "crashed" / "metrics.jsonl").read_text().splitlines()]
  assert [l["step"] for l in lines] == [150, 300, 450, 600]


@pytest.mark.parametrize("kind", ["best", "latest"])
def test_crash_between_a_checkpoint_and_its_digest_resumes(tmp_path, data, straight, kind,
                                                           monkeypatch):
  """The process dies after orbax saved step 450 and before its digest was recorded: the
  run is refused for loading with a word to resume it, and resumes exactly (from step
  300, whose best checkpoint is still kept)."""
  from dlom_jax.train import trainer
  model = p2ft(data)
  params = model.init(jax.random.PRNGKey(0))
  train, val, _, _ = data
  straight, straight_dir = straight
  lines = [json.loads(l) for l in (straight_dir / "metrics.jsonl").read_text().splitlines()]
  assert lines[2]["val_loss"] < lines[1]["val_loss"]  # step 450 is a new best
  record = trainer.write_digest

  def dies_at_450(workdir, which, step):
    if (which, step) == (kind, 450):
      raise KeyboardInterrupt("killed")
    record(workdir, which, step)

  monkeypatch.setattr(trainer, "write_digest", dies_at_450)
  with pytest.raises(KeyboardInterrupt):
    fit(model.loss, params, train, val, TC, tmp_path / "run", card=model.card(), progress=False)
  monkeypatch.setattr(trainer, "write_digest", record)
  assert "450" in {p.name for p in (tmp_path / "run" / "checkpoints" / kind).iterdir()}
  if kind == "best":
    with pytest.raises(CheckpointError, match="step 450 is not in .*interrupted while saving "
                                              r"it \(resume it\)"):
      restore_best(tmp_path / "run", params)
  resumed = fit(model.loss, params, train, val, TC, tmp_path / "run", card=model.card(),
                progress=False)
  assert resumed.resumed_from == 300
  _leaves_equal(resumed.state.params, straight.state.params)
  assert resumed.best_step == straight.best_step
  _leaves_equal(restore_best(tmp_path / "run", params), straight.params)
  lines = [json.loads(l) for l in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
  assert [l["step"] for l in lines] == [150, 300, 450, 600]


def test_mismatched_and_corrupt_checkpoints_rejected(tmp_path, data):
  model = p2ft(data)
  params = model.init(jax.random.PRNGKey(0))
  train, val, kp_stats, w_stats = data
  tc = dataclasses.replace(TC, steps=100, eval_every=50)
  fit(model.loss, params, train, val, tc, tmp_path / "run", card=model.card(), progress=False)
  # Another architecture in the same directory.
  other = build("p2ft", dataclasses.replace(SMALL, p2ft_hidden=(8, 8)), kp_stats, w_stats)
  with pytest.raises(CheckpointError, match="different model or config.*net.hidden"):
    fit(other.loss, other.init(jax.random.PRNGKey(0)), train, val, tc, tmp_path / "run",
        card=other.card(), progress=False)
  with pytest.raises(CheckpointError, match="do not match|cannot restore"):
    restore_best(tmp_path / "run", other.init(jax.random.PRNGKey(0)))
  # One flipped byte in the largest file (the arrays) of the best step that loads (the
  # newest of the two kept) gives other weights unless the recorded digest catches it.
  best = tmp_path / "run" / "checkpoints" / "best"
  newest = max((p for p in best.iterdir() if p.name.isdigit()), key=lambda p: int(p.name))
  files = [p for p in newest.rglob("*") if p.is_file()]
  assert files
  biggest = max(files, key=lambda f: f.stat().st_size)
  good = biggest.read_bytes()
  biggest.write_bytes(good[:-9] + bytes([good[-9] ^ 0xFF]) + good[-8:])
  with pytest.raises(CheckpointError, match="have changed since training wrote them"):
    restore_best(tmp_path / "run", params)
  biggest.write_bytes(good)
  restore_best(tmp_path / "run", params)
  # The same for the train state a resumed run would go on from.
  files = [p for p in (tmp_path / "run" / "checkpoints" / "latest" / "100").rglob("*")
           if p.is_file()]
  biggest = max(files, key=lambda f: f.stat().st_size)
  good = biggest.read_bytes()
  biggest.write_bytes(good[:-9] + bytes([good[-9] ^ 0xFF]) + good[-8:])
  with pytest.raises(CheckpointError, match="latest checkpoint of step 100 have changed"):
    fit(model.loss, params, train, val, tc, tmp_path / "run", card=model.card(), progress=False)
  biggest.write_bytes(good)
  files = [p for p in (tmp_path / "run" / "checkpoints" / "best").rglob("*") if p.is_file()]
  # Damaged checkpoint files in a directory without the digest (one written before it was
  # recorded): orbax's own failure, named.
  (tmp_path / "run" / "checkpoints" / "best_sha256.json").unlink()
  for f in files:
    f.write_bytes(b"\0garbage")
  with pytest.raises(CheckpointError, match="cannot restore the best checkpoint"):
    restore_best(tmp_path / "run", params)
  (tmp_path / "run" / "card.json").write_text("{not json")
  with pytest.raises(CheckpointError, match="corrupt model card"):
    read_card(tmp_path / "run")
  with pytest.raises(CheckpointError, match="no card.json"):
    read_card(tmp_path / "nowhere")


@pytest.mark.parametrize("name", ["p2ft", "f2pt", "vit_p2ft", "dit_f2pt"])
def test_shapes_and_normalisation(name, data):
  _, val, kp_stats, w_stats = data
  model = build(name, SMALL, kp_stats, w_stats)
  params = model.init(jax.random.PRNGKey(0))
  x = val["x"][:6] if name.endswith("p2ft") else val["y"][:6]
  y = val["y"][:6] if name.endswith("p2ft") else val["x"][:6]
  out = jax.jit(model.predict)(params, jnp.asarray(x))
  assert out.shape == y.shape
  assert np.isfinite(np.asarray(out)).all()
  assert jax.jit(model.predict)(params, jnp.asarray(x[0])).shape == y.shape[1:]
  loss = model.loss(params, {"x": jnp.asarray(x), "y": jnp.asarray(y)}, jax.random.PRNGKey(1))
  assert np.isfinite(float(loss))
  stats = model.y_stats
  np.testing.assert_allclose(np.asarray(stats.denormalize(stats.normalize(y))), y, rtol=1e-5,
                             atol=1e-6)
  # The network's output is in normalised units and the prediction carries the output
  # field's scale: doubling that field's std doubles the prediction's distance from its mean.
  wide = lambda f: FieldStats(f.mean, 2 * f.std)
  wider = (build(name, SMALL, kp_stats, wide(w_stats)) if name.endswith("p2ft")
           else build(name, SMALL, wide(kp_stats), w_stats))
  out2 = jax.jit(wider.predict)(params, jnp.asarray(x))
  np.testing.assert_allclose(np.asarray(out2 - stats.mean), 2 * np.asarray(out - stats.mean),
                             rtol=1e-4, atol=1e-7)
  if name == "p2ft":
    assert model.in_dim == 2 * N_KEYPOINTS


def test_f2pt_mlp_layers_follow_the_paper(data):
  _, _, kp_stats, w_stats = data
  paper = TransformersConfig()
  for name, widths, n_in, n_out in (("p2ft", (64, 128, 128, 64, 16), 10, 3),
                                    ("f2pt", (16, 64, 128, 128, 64), 3, 10)):
    params = build(name, paper, kp_stats, w_stats).init(jax.random.PRNGKey(0))
    dense = params["params"]
    shapes = [dense[f"Dense_{i}"]["kernel"].shape for i in range(len(widths) + 1)]
    assert [s[1] for s in shapes] == list(widths) + [n_out]
    assert shapes[0][0] == n_in
    assert all(np.all(dense[f"Dense_{i}"]["bias"] == 0) for i in range(len(widths) + 1))


def test_transformer_experiment_runs_end_to_end(tmp_path):
  from dlom_jax.train import representation as train_transformers
  from dlom_jax.config import apply_overrides
  cfg = apply_overrides(get_preset("test"), ["--transformers.models=p2ft,f2pt",
                                             "--transformers.train.steps=100"]).validate()
  results = train_transformers.train_and_evaluate(cfg, tmp_path, progress=False)
  assert set(results["models"]) == {"p2ft", "f2pt"}
  # The reported test errors are those of the saved best checkpoints on the test split.
  from dlom_jax.data import load_dataset
  ds = load_dataset(tmp_path / "dataset")
  kp, wr = train_transformers.state_pairs(ds, ds.splits()["test"])
  p2ft, p_params = load_model(tmp_path / "p2ft")
  f2pt, f_params = load_model(tmp_path / "f2pt")
  mae = np.abs(np.asarray(p2ft.predict(p_params, jnp.asarray(kp))) - wr).mean(0)
  np.testing.assert_allclose(results["models"]["p2ft"]["mae"], mae, rtol=1e-4)
  dist = np.linalg.norm((np.asarray(f2pt.predict(f_params, jnp.asarray(wr))) - kp).reshape(
      len(kp), -1, 2), axis=-1)
  assert results["models"]["f2pt"]["keypoint_error_mm"] == pytest.approx(1e3 * dist.mean(),
                                                                          rel=1e-4)
  assert results["dataset"]["test_states"] == len(kp)
  assert (tmp_path / "transformers_cases.png").exists()
  with pytest.raises(DatasetError, match="no dataset there"):  # a named path must hold one
    train_transformers.train_and_evaluate(cfg, tmp_path / "again", tmp_path / "datset",
                                          progress=False)
