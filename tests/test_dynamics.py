"""EA-PE-GAT and its baselines: the encoder's equation, graphs, shapes, training, gradients."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flax.linen as nn

from dlom_jax.models import dynamics, layers
from dlom_jax.models.dynamics import explicit_action_encoder, node_types, radius_graph

# Clean normalised one-step loss that a tiny run (400 steps) must reach on the test
# preset's 32 training windows; untrained models score 0.5 to 1.5. It must also fall
# below this fraction of the untrained model's.
LOSS_THRESHOLD = 0.5
IMPROVEMENT = 0.6


def test_explicit_action_encoder_hand_computed():
  kp = jnp.array([[0.0, 0.0], [0.5, 0.0], [1.0, 0.0]])
  pose = jnp.array([1.0, 0.0, 0.0])
  rigid = jnp.array([False, True, True])
  dt = 0.1
  # A quarter turn about the end-effector: the neighbour at (0.5, 0) swings to (1, -0.5).
  out = explicit_action_encoder(kp, pose, jnp.array([0.0, 0.0, (math.pi / 2) / dt]), dt, rigid)
  np.testing.assert_allclose(np.asarray(out), [[0, 0], [1.0, -0.5], [1.0, 0.0]], atol=1e-6)
  # A pure translation moves the rigid nodes by u * dt and leaves the rest.
  out = explicit_action_encoder(kp, pose, jnp.array([0.2, -0.1, 0.0]), dt, rigid)
  np.testing.assert_allclose(np.asarray(out), [[0, 0], [0.52, -0.01], [1.02, -0.01]], atol=1e-6)
  # Both: rotate by 0.3 rad about r_e, then translate.
  u = jnp.array([0.1, 0.3, 3.0])
  out = explicit_action_encoder(kp, pose, u, dt, rigid)
  c, s = math.cos(0.3), math.sin(0.3)
  expected = np.array([1.0, 0.0]) + np.array([0.01, 0.03]) + np.array([[c, -s], [s, c]]) @ [-0.5, 0]
  np.testing.assert_allclose(np.asarray(out[1]), expected, atol=1e-6)


def test_a_rod_that_never_moves_gives_no_output_scale():
  """The model's output is step_std times the net's: a training split with no motion is
  refused by name, not a division by zero that surfaces as a NaN loss in training."""
  still = {"keypoints": np.ones((3, 5, 4, 2), np.float32), "actions": np.ones((3, 4, 3))}
  with pytest.raises(ValueError, match="displacement has std 0.0: the rod never moves"):
    dynamics.DynamicsStats.from_dataset(still, np.arange(3))
  moving = dict(still, keypoints=np.cumsum(np.ones((3, 5, 4, 2), np.float32), axis=1)
                * np.linspace(1, 2, 4)[None, None, :, None])
  stats = dynamics.DynamicsStats.from_dataset(moving, np.arange(3))
  np.testing.assert_allclose(stats.step_std, np.diff(moving["keypoints"], axis=1)[:, :, 1:].std(),
                             rtol=1e-6)
  # Constant actions (a policy that never turns) keep their scale 1, not 1e9.
  assert stats.action_std == (1.0, 1.0, 1.0)
  turning = dict(moving, actions=np.stack([np.ones((3, 4)), np.zeros((3, 4)),
                                           np.arange(12.0).reshape(3, 4)], axis=-1))
  np.testing.assert_allclose(dynamics.DynamicsStats.from_dataset(turning, np.arange(3)).action_std,
                             (1.0, 1.0, np.arange(12.0).std()))


def test_radius_graph_masks():
  x = jnp.stack([jnp.arange(6) * 0.1, jnp.zeros(6)], axis=-1)
  mask = np.asarray(radius_graph(x, 0.25))
  assert mask.shape == (6, 6) and not mask.diagonal().any()
  np.testing.assert_array_equal(mask, mask.T)  # both directions
  # Two neighbours on each side, fewer at the ends.
  assert mask.sum(axis=1).tolist() == [2, 3, 4, 4, 3, 2]
  assert mask[0, 2] and not mask[0, 3]
  # A rod curled back on itself links nodes far apart along it.
  curled = jnp.array([[0, 0], [0.3, 0], [0.6, 0], [0.6, 0.3], [0.3, 0.3], [0.05, 0.05]])
  assert bool(radius_graph(curled, 0.25)[0, 5])


def test_node_types():
  t = node_types(5)
  assert t.shape == (5, 3) and t[0].tolist() == [1, 0, 0] and t[-1].tolist() == [0, 1, 0]
  assert (t[1:-1] == [0, 0, 1]).all()


class _FlaxGRU(nn.Module):
  @nn.compact
  def __call__(self, x):
    for _ in range(2):
      x = nn.RNN(nn.GRUCell(8, kernel_init=layers.KERNEL_INIT,
                            recurrent_kernel_init=layers.KERNEL_INIT,
                            bias_init=layers.BIAS_INIT))(x)
    return x


class _OurGRU(nn.Module):
  @nn.compact
  def __call__(self, x):
    for i in range(2):
      x = layers.GRU(8, name=f"GRUCell_{i}")(x)
    return x


class _FlaxAttention(nn.Module):
  @nn.compact
  def __call__(self, x):
    return nn.MultiHeadDotProductAttention(num_heads=3, qkv_features=12, out_features=10)(x, x)


class _OurAttention(nn.Module):
  @nn.compact
  def __call__(self, x):
    return layers.SelfAttention(3, 4, 10, name="MultiHeadDotProductAttention_0")(x)


@pytest.mark.parametrize("flax_module, ours, shape", [
    (_FlaxGRU, _OurGRU, (4, 5, 7)), (_FlaxAttention, _OurAttention, (2, 6, 10))])
def test_fused_layers_match_flax(flax_module, ours, shape):
  """GRU and SelfAttention are Flax's GRUCell RNN and self-attention as fewer products:
  the same parameter tree and initial values (checkpoints load either way), the same
  outputs and input gradients."""
  x = jax.random.normal(jax.random.key(1), shape)
  theirs_p, ours_p = flax_module().init(jax.random.key(0), x), ours().init(jax.random.key(0), x)
  assert jax.tree_util.tree_structure(theirs_p) == jax.tree_util.tree_structure(ours_p)
  for a, b in zip(jax.tree_util.tree_leaves(theirs_p), jax.tree_util.tree_leaves(ours_p)):
    np.testing.assert_array_equal(a, b)
  # Random parameters everywhere (zero biases would hide a misplaced one).
  leaves, tree = jax.tree_util.tree_flatten(theirs_p)
  keys = jax.random.split(jax.random.key(2), len(leaves))
  params = tree.unflatten([0.5 * jax.random.normal(k, a.shape) for k, a in zip(keys, leaves)])
  y_theirs, y_ours = flax_module().apply(params, x), ours().apply(params, x)
  np.testing.assert_allclose(y_ours, y_theirs, rtol=1e-5, atol=1e-6)
  grad = lambda m: jax.grad(lambda v: jnp.sum(jnp.sin(m().apply(params, v))))(x)
  np.testing.assert_allclose(grad(ours), grad(flax_module), rtol=1e-4, atol=1e-5)


@pytest.fixture(scope="module")
def windows(tmp_path_factory, test_cfg):
  from dlom_jax.data import open_dataset
  from dlom_jax.train.dynamics import build_model, one_step_windows
  ds = open_dataset(test_cfg, tmp_path_factory.mktemp("dyn") / "ds", collect_missing=True,
                    progress=False)
  train = ds.splits()["train"]
  data = one_step_windows(ds, train, test_cfg.dynamics.history)
  return ds, train, data, build_model


@pytest.mark.parametrize("name", dynamics.NAMES)
def test_shapes_training_and_gradients(name, windows, test_cfg, tmp_path):
  from dlom_jax.train import fit
  ds, train_idx, data, build_model = windows
  model = build_model(name, test_cfg, ds, train_idx)
  params = model.init(jax.random.PRNGKey(0))
  h, k = model.history, test_cfg.sim.n_keypoints
  kp = jnp.asarray(data["keypoints"][:4, :h])
  act = jnp.asarray(data["actions"][:4])
  pose = jnp.asarray(data["ee_pose"][:4, h - 1])
  assert model.predict(params, kp, act, pose).shape == (4, k, 2)
  assert model.predict(params, kp[0], act[0], pose[0]).shape == (k, 2)
  # The clamped keypoint stays at the origin.
  np.testing.assert_allclose(np.asarray(model.predict(params, kp, act, pose))[:, 0], 0.0,
                             atol=1e-6)

  clean = functools.partial(model.loss, noise=False)
  initial = float(clean(params, jax.tree_util.tree_map(jnp.asarray, data), jax.random.PRNGKey(0)))
  result = fit(model.loss, params, data, data, test_cfg.dynamics.train.__class__(
      steps=400, batch_size=16, eval_every=400, val_samples=256), tmp_path / name,
      card=model.card(), progress=False, val_loss_fn=clean)
  assert result.best_val < LOSS_THRESHOLD, (initial, result.best_val)
  assert result.best_val < IMPROVEMENT * initial, (initial, result.best_val)

  # A 200-step rollout is differentiable in the actions with finite, non-zero gradients.
  def final_error(actions):
    traj = model.rollout(result.params, kp[0], act[0, :h - 1], pose[0], actions)
    return jnp.sum(jnp.square(traj[-1] - kp[0, -1]))

  actions = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (200, 3)) * 0.02, jnp.float32)
  value, grad = jax.jit(jax.value_and_grad(final_error))(actions)
  assert grad.shape == (200, 3)
  assert np.isfinite(float(value)) and np.isfinite(np.asarray(grad)).all()
  # The reverse-mode gradient through the rematerialised scan is the derivative that
  # forward mode computes (finite differences are no reference: the radius graph's edges
  # switch on and off, and the ReLUs kink).
  direction = jnp.asarray(np.random.default_rng(1).normal(size=(200, 3)), jnp.float32)
  _, forward = jax.jit(lambda u, d: jax.jvp(final_error, (u,), (d,)))(actions, direction)
  reverse = float(jnp.vdot(grad, direction))
  assert abs(reverse) > 1e-6 and reverse == pytest.approx(float(forward), rel=1e-3), name
  if name == "ea_pe_gat":  # keeping the activations (the MPC's remat=False), or unrolling
    # the scan, changes no gradient
    def grad_of(remat, unroll=1):
      m = dataclasses.replace(model, unroll=unroll)
      return jax.jit(jax.grad(lambda u: jnp.sum(jnp.square(m.rollout(
          result.params, kp[0], act[0, :h - 1], pose[0], u, remat=remat)[-1]))))(actions[:20])
    np.testing.assert_allclose(grad_of(False), grad_of(True), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(grad_of(False, unroll=4), grad_of(True), rtol=1e-5, atol=1e-9)


def test_model_restores_from_its_directory(windows, test_cfg, tmp_path):
  from dlom_jax.train import fit
  ds, train_idx, data, build_model = windows
  model = build_model("ea_pe_gat", test_cfg, ds, train_idx)
  params = model.init(jax.random.PRNGKey(0))
  result = fit(model.loss, params, data, data, test_cfg.dynamics.train.__class__(
      steps=20, batch_size=8, eval_every=20, val_samples=32), tmp_path / "m", card=model.card(),
      progress=False)
  rebuilt, restored = dynamics.load_model(tmp_path / "m")
  h = model.history
  args = (jnp.asarray(data["keypoints"][:3, :h]), jnp.asarray(data["actions"][:3]),
          jnp.asarray(data["ee_pose"][:3, h - 1]))
  np.testing.assert_allclose(np.asarray(rebuilt.predict(restored, *args)),
                             np.asarray(model.predict(result.params, *args)), rtol=1e-6)


def test_prediction_experiments_run_end_to_end(tmp_path, test_cfg):
  from dlom_jax.config import apply_overrides
  from dlom_jax.train.dynamics import evaluate_prediction, train_all
  cfg = apply_overrides(test_cfg, ["--dynamics.models=ea_pe_gat,mlp",
                                   "--dynamics.train.steps=50"]).validate()
  with pytest.raises(ValueError, match=r"models=\(\): name at least one model"):
    train_all(cfg, tmp_path / "none", models=(), progress=False)  # not cfg's, silently
  train_all(cfg, tmp_path, progress=False)
  from dlom_jax.train import CheckpointError
  with pytest.raises(CheckpointError, match="no trained ga_net under"):  # named, not trained
    evaluate_prediction(apply_overrides(cfg, ["--dynamics.models=ea_pe_gat,mlp,ga_net"]),
                        tmp_path, progress=False)
  results = evaluate_prediction(cfg, tmp_path, progress=False)
  assert set(results["models"]) == {"ea_pe_gat", "mlp"}
  assert len(results["models"]["mlp"]["rmse_mm"]) == cfg.dynamics.eval_horizon
  rmse = {n: r["rmse_mm"] for n, r in results["models"].items()}
  assert results["ratios"]["mlp_over_ea_pe_gat"]["ours"] == pytest.approx(
      np.mean(rmse["mlp"]) / np.mean(rmse["ea_pe_gat"]))
  # Step 1 of the rollout is one prediction of the saved model on the test windows.
  from dlom_jax.data import load_dataset
  from dlom_jax.train.dynamics import test_windows
  ds = load_dataset(tmp_path / "dataset")
  h = cfg.dynamics.history
  batch = test_windows(ds, ds.splits()["test"], h, cfg.dynamics.eval_horizon)
  for name in ("ea_pe_gat", "mlp"):
    model, params = dynamics.load_model(tmp_path / name)
    pred = np.asarray(model.predict(params, jnp.asarray(batch["keypoints"][:, :h]),
                                    jnp.asarray(batch["actions"][:, :h]),
                                    jnp.asarray(batch["ee_pose"][:, h - 1])))
    err = np.sum((pred - batch["keypoints"][:, h]) ** 2, axis=-1)
    assert rmse[name][0] == pytest.approx(1e3 * np.sqrt(err.mean()), rel=1e-3), name
  assert (tmp_path / "dynamics_rmse.png").exists() and (tmp_path / "dynamics_time.png").exists()


def test_the_rollout_moves_the_gripper_as_the_simulator_does_at_the_rim(test_cfg,
                                                                        untrained_dynamics):
  """With the plant's workspace the model's predicted poses follow the simulator's command
  projection (the MPC plans with what the robot executes); without it they leave the disc."""
  from dlom_jax.sim.env import Workspace, project_command
  model, params = untrained_dynamics
  ws, k, h = Workspace.of(test_cfg.sim), test_cfg.sim.n_keypoints, model.history
  pose = jnp.array([ws.radius * 0.999, 0.0, 0.0])
  history = jnp.repeat(jnp.stack([jnp.linspace(0, ws.radius, k), jnp.zeros(k)], -1)[None], h, 0)
  actions = jnp.tile(jnp.array([0.05, 0.05, 0.0]), (6, 1))  # outward and along the rim
  state = (history, jnp.zeros((h - 1, 3)), pose)
  expected = pose
  plant = model.for_plant(ws)
  for u in actions:
    state, _ = plant.advance(params, state, u)
    expected, applied, _ = project_command(ws, expected, u)
    np.testing.assert_allclose(np.asarray(state[2]), np.asarray(expected), atol=1e-6)
    np.testing.assert_allclose(np.asarray(state[1][-1]), np.asarray(applied), atol=1e-5)
  assert float(jnp.linalg.norm(state[2][:2])) <= ws.radius + 1e-6
  free = (history, jnp.zeros((h - 1, 3)), pose)
  for u in actions:
    free, _ = model.advance(params, free, u)
  assert float(jnp.linalg.norm(free[2][:2])) > ws.radius + 0.01  # recorded-action mode
  with pytest.raises(ValueError, match="control step"):
    model.for_plant(Workspace(ws.u_max, 2 * ws.control_dt, ws.radius, ws.max_angle))


def test_the_straight_through_projection_predicts_the_same_and_passes_a_gradient_at_the_bound(
    test_cfg, untrained_dynamics):
  """control.projection_gradient="straight_through" changes the derivative, not the
  prediction: where theta sits at its clip the exact derivative of the predicted pose in
  the turn command is zero (the stall it exists to remove), the straight-through one dt."""
  from dlom_jax.config import ConfigError, apply_overrides
  from dlom_jax.config.schema import PROJECTION_GRADIENTS
  from dlom_jax.sim.env import Workspace
  assert PROJECTION_GRADIENTS == dynamics.PROJECTION_GRADIENTS
  sim = test_cfg.sim
  model, params = untrained_dynamics
  ws, k, h = Workspace.of(sim), sim.n_keypoints, model.history
  history = jnp.repeat(jnp.stack([jnp.linspace(0, 0.5, k), jnp.zeros(k)], -1)[None], h, 0)
  # theta at its bound, turned further; x at the rim, pushed outward.
  pose = jnp.array([ws.radius, 0.0, ws.max_angle])
  u = jnp.array([0.03, 0.01, 0.2])
  exact, through = (model.for_plant(ws, g) for g in ("exact", "straight_through"))

  def predicted(m, u):  # (the next state, its keypoints)
    return m.advance(params, (history, jnp.zeros((h - 1, 3)), pose), u)

  (s_e, kp_e), (s_t, kp_t) = predicted(exact, u), predicted(through, u)
  for a, b in zip(jax.tree_util.tree_leaves((s_e, kp_e)), jax.tree_util.tree_leaves((s_t, kp_t))):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-6)
  assert float(s_e[2][2]) == pytest.approx(ws.max_angle)  # the clip held
  jac_e, jac_t = (np.asarray(jax.jacobian(lambda u: predicted(m, u)[0][2])(u))
                  for m in (exact, through))
  assert jac_e[2, 2] == 0.0
  assert jac_t[2, 2] == pytest.approx(sim.control_dt)
  np.testing.assert_allclose(jac_t, np.eye(3) * sim.control_dt, atol=1e-7)
  # The gradient reaches the keypoints too: the applied u is what the model sees.
  g_e, g_t = (np.asarray(jax.grad(lambda u: jnp.sum(predicted(m, u)[1]))(u))
              for m in (exact, through))
  assert np.all(np.isfinite(g_t)) and g_e[2] == 0.0 and abs(g_t[2]) > 1e-6, (g_e, g_t)
  # A plant's limits set again (as closed_loop.run_episode does) keep the chosen gradient.
  assert through.for_plant(ws).projection_gradient == "straight_through"
  assert model.for_plant(ws).projection_gradient == "exact"
  with pytest.raises(ValueError, match="projection_gradient='straight'"):
    model.for_plant(ws, "straight")
  with pytest.raises(ConfigError, match="control.projection_gradient"):
    apply_overrides(test_cfg, ["--control.projection_gradient=straight"]).validate()


def test_rigid_neighbours_out_of_range_are_refused(test_cfg):
  from dlom_jax.config import ConfigError, apply_overrides
  with pytest.raises(ConfigError, match="dynamics.rigid_neighbours=-1"):
    apply_overrides(test_cfg, ["--dynamics.rigid_neighbours=-1"]).validate()
  with pytest.raises(ConfigError, match="dynamics.rigid_neighbours=4: the rod has"):
    apply_overrides(test_cfg, ["--dynamics.rigid_neighbours=4"]).validate()
  stats = dynamics.DynamicsStats(0.003, (0.02, 0.02, 0.08))
  bad = dataclasses.replace(test_cfg.dynamics, rigid_neighbours=-1)
  with pytest.raises(ValueError, match="rigid_neighbours=-1"):
    dynamics.build("ea_pe_gat", bad, stats, test_cfg.sim.n_keypoints, 0.1)


def test_loading_a_directory_of_another_model_kind_is_refused(tmp_path, test_cfg):
  from dlom_jax.models import representation
  from dlom_jax.train.trainer import CheckpointError, write_card
  stats = dynamics.DynamicsStats(0.003, (0.02, 0.02, 0.08))
  model = dynamics.build("mlp", test_cfg.dynamics, stats, test_cfg.sim.n_keypoints, 0.1)
  write_card(tmp_path, model.card())
  with pytest.raises(CheckpointError, match="holds a 'dynamics' model .*not a representation"):
    representation.load_model(tmp_path)
  # Training another list of models, or evaluating further, reuses the directory; another
  # network size does not.
  for change, ok in (({"models": ("mlp",), "eval_horizon": 5}, True),
                     ({"mlp_hidden": (8,)}, False)):
    other = dynamics.build("mlp", dataclasses.replace(test_cfg.dynamics, **change), stats,
                           test_cfg.sim.n_keypoints, 0.1)
    if ok:
      write_card(tmp_path, other.card())
    else:
      with pytest.raises(CheckpointError, match="first: cfg.mlp_hidden"):
        write_card(tmp_path, other.card())
  # A card and no checkpoint: named, and loading leaves no empty checkpoint folders behind.
  with pytest.raises(CheckpointError, match="no best checkpoint"):
    dynamics.load_model(tmp_path)
  assert not (tmp_path / "checkpoints").exists()
  # A card whose scales no training split gives (the digest covers the checkpoint, not
  # the card) is named, not loaded to predict NaN or inf.
  import json
  card = json.loads((tmp_path / "card.json").read_text())
  for scale in (0.0, float("nan")):
    card["stats"]["step_std"] = scale
    (tmp_path / "card.json").write_text(json.dumps(card))
    with pytest.raises(CheckpointError, match="step_std and the 3 action_std must be finite"):
      dynamics.load_model(tmp_path)
  card["stats"]["step_std"] = 0.003
  for field, value in (("dt", "0.1"), ("n_keypoints", 0)):
    (tmp_path / "card.json").write_text(json.dumps({**card, field: value}))
    with pytest.raises(CheckpointError, match=f"{field}={value!r}: the card's {field} must be"):
      dynamics.load_model(tmp_path)
  from dlom_jax.config import TransformersConfig
  from dlom_jax.data import FieldStats
  rep = representation.build("p2ft", TransformersConfig(), FieldStats(np.zeros(4), np.ones(4)),
                             FieldStats(np.zeros(3), np.array([1.0, 0.0, 1.0])))
  (tmp_path / "rep").mkdir()
  (tmp_path / "rep" / "card.json").write_text(json.dumps(rep.card()))
  with pytest.raises(CheckpointError, match=r"card.json does not describe.*std \[1.0, 0.0, "):
    representation.load_model(tmp_path / "rep")
