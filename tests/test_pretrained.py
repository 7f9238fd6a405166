"""The committed pretrained transformers load from their directories and still work."""

import json
from pathlib import Path

import numpy as np
import pytest

from dlom_jax.config import get_preset
from dlom_jax.models import load_model
from dlom_jax.sim import DLOEnv

ROOT = Path(__file__).resolve().parent.parent / "pretrained" / "transformers"
# Settled arcs of the paper rod (shapes like the training data's, but at rest), held by a
# pure moment: Fx = Fy = 0. The committed moving-data checkpoints measured, per arc,
# F2PT errors of 9.9, 21.0 and 35.1 mm, P2FT moments within 8-21% and forces of at most
# 1.2e-3 N (their test MAE is 1.6e-3 N); a broken or mismatched checkpoint is far off.
BENDS = (1.5, -2.5, 3.0)
F2PT_ARC_ERROR_M = (0.012, 0.025, 0.040)
P2FT_MOMENT_RTOL = 0.25
P2FT_FORCE_ATOL_N = 2e-3


@pytest.fixture(scope="module")
def arcs():
  env = DLOEnv(get_preset("paper").sim)
  return [env.reset(bend=b, forward=False) for b in BENDS]


def test_pretrained_p2ft_and_f2pt(arcs):
  p2ft, p_params = load_model(ROOT / "p2ft")
  f2pt, f_params = load_model(ROOT / "f2pt")
  assert p2ft.in_dim == 22 and f2pt.in_dim == 3
  for s, bound in zip(arcs, F2PT_ARC_ERROR_M):
    keypoints, wrench = np.asarray(s.keypoints), np.asarray(s.wrench)
    predicted = np.asarray(p2ft.predict(p_params, keypoints.reshape(-1)))
    assert predicted.shape == (3,)
    np.testing.assert_allclose(predicted[2], wrench[2], rtol=P2FT_MOMENT_RTOL)
    np.testing.assert_allclose(predicted[:2], 0.0, atol=P2FT_FORCE_ATOL_N)
    shape = np.asarray(f2pt.predict(f_params, wrench)).reshape(-1, 2)
    assert np.linalg.norm(shape - keypoints, axis=-1).mean() < bound
  # A wrong width is refused, not broadcast against the normaliser; a NaN is named.
  with pytest.raises(ValueError, match=r"f2pt: input of shape \(4, 1\), expected \(\.\.\., 3\)"):
    f2pt.predict(f_params, np.ones((4, 1)))
  with pytest.raises(ValueError, match=r"p2ft: input row 1 = .* is not finite"):
    p2ft.predict(p_params, np.stack([keypoints.reshape(-1), np.full(22, np.nan)]))


# A held arc stays put: the pretrained EA-PE-GAT's one-step error on those was ~0.1 mm;
# a broken or mismatched checkpoint moves keypoints by centimetres.
HELD_ARC_STEP_M = 2e-3


def test_pretrained_ea_pe_gat_predicts_a_held_rod(arcs):
  import jax.numpy as jnp
  from dlom_jax.models import dynamics
  model, params = dynamics.load_model(ROOT.parent / "dynamics" / "ea_pe_gat")
  assert model.name == "ea_pe_gat" and model.n_keypoints == 11
  for s in arcs:
    history = jnp.repeat(s.keypoints[None], model.history, axis=0)
    nxt = np.asarray(model.predict(params, history, jnp.zeros((model.history, 3)), s.ee_pose))
    assert nxt.shape == (11, 2)
    assert np.linalg.norm(nxt - np.asarray(s.keypoints), axis=-1).max() < HELD_ARC_STEP_M
  # A history of another length, or too few actions, would run through vmap and the
  # graph and predict nonsense: refused with the shapes named.
  h = model.history
  with pytest.raises(ValueError, match=rf"keypoints of shape \({h + 2}, 11, 2\), expected "
                                       rf"\({h}, 11, 2\)"):
    model.predict(params, jnp.repeat(s.keypoints[None], h + 2, axis=0), jnp.zeros((h + 2, 3)),
                  s.ee_pose)
  with pytest.raises(ValueError, match=rf"actions of shape \(1, 3\), expected \({h}, 3\)"):
    model.predict(params, history, jnp.zeros((1, 3)), s.ee_pose)
  with pytest.raises(ValueError, match=rf"past_actions of shape \({h}, 3\)"):
    model.rollout(params, history, jnp.zeros((h, 3)), s.ee_pose, jnp.zeros((4, 3)))


def test_pretrained_static_pair_maps_the_suites_equilibria():
  """The committed equilibrium-trained P2FT and F2PT on the committed suites' MJX equilibria
  (drawn from other seeds than their training data): F2PT measured 2.3 mm median (28 mm
  mean, a few shapes near a fold dominating it), P2FT within 1e-3 N. A broken or
  moving-data checkpoint is centimetres off (the moving F2PT: 52 mm median)."""
  from dlom_jax.control.benchmark import load_pair
  pair = load_pair(ROOT.parent / "static", "equilibria", sim=get_preset("paper").sim)
  with np.load(ROOT.parent.parent / "results" / "tasks_paper.npz") as z:
    kp = np.concatenate([z["paper/start_keypoints"], z["extended/start_keypoints"]])
    wrench = np.concatenate([z["paper/start_wrench"], z["extended/start_wrench"]])
  import jax
  shape = np.asarray(jax.jit(lambda w: pair.f2pt.predict(pair.f2pt_params, w))(wrench))
  err = np.linalg.norm(shape.reshape(kp.shape) - kp, axis=-1).mean(-1)
  assert np.median(err) < 0.005, np.median(err)
  predicted = np.asarray(jax.jit(lambda x: pair.p2ft.predict(pair.p2ft_params, x))(
      kp.reshape(len(kp), -1)))
  assert np.median(np.abs(predicted - wrench), axis=0).max() < 1e-3
  # Outside its training range it refuses to extrapolate.
  with pytest.raises(ValueError, match="outside the trained range"):
    pair.f2pt.predict(pair.f2pt_params, np.array([1.0, 0.0, 0.0]))


def test_the_committed_models_refuse_another_rod_by_name(tmp_path):
  """Each committed model directory's training config names its rod: a run of another rod
  is refused, the field named; a plant-side field (the settling criterion) is not a rod."""
  import dataclasses
  from dlom_jax.control.benchmark import check_model_rod
  from dlom_jax.train.trainer import CheckpointError
  sim = get_preset("paper").sim
  for name in ("transformers", "static", "dynamics"):
    check_model_rod(ROOT.parent / name, sim)
    check_model_rod(ROOT.parent / name, dataclasses.replace(sim, equilibrium_settle_steps=7))
    with pytest.raises(CheckpointError, match=f"{name}: models trained on another rod than "
                       r"this run's \(first difference, config.json vs ours: "
                       "sim.young_modulus: 10000000.0 vs 20000000.0"):
      check_model_rod(ROOT.parent / name, dataclasses.replace(sim, young_modulus=2e7))
  with pytest.raises(CheckpointError, match="sim.n_capsules: 40 vs 4"):
    check_model_rod(ROOT.parent / "transformers", get_preset("test").sim)
  # The planner's loader checks the dynamics model's directory too.
  from dlom_jax.control.benchmark import load_models
  other = tmp_path / "dynamics"
  other.mkdir()
  saved = json.loads((ROOT.parent / "dynamics" / "config.json").read_text())
  saved["sim"]["density"] = 2000.0
  (other / "config.json").write_text(json.dumps(saved))
  with pytest.raises(CheckpointError, match="dynamics: models trained on another rod .*"
                     "sim.density: 2000.0 vs 1000.0"):
    load_models(ROOT, other, sim=sim)
  # The studies' loader passes the run's rod (refused before the tasks are read).
  from dlom_jax.config import apply_overrides
  from dlom_jax.control.benchmark import load_study_inputs
  stiffer = apply_overrides(get_preset("paper"), ["--sim.young_modulus=2e7"]).validate()
  with pytest.raises(CheckpointError, match="transformers: models trained on another rod"):
    load_study_inputs(stiffer, tmp_path / "none.npz", ("paper",), False, False)


def test_every_committed_checkpoint_carries_the_digest_of_its_files():
  from dlom_jax.train.trainer import BEST_DIGEST, checkpoint_digest
  cards = sorted((ROOT.parent).rglob("card.json"))
  assert len(cards) >= 7
  for card in cards:
    record = json.loads((card.parent / "checkpoints" / BEST_DIGEST).read_text())
    step_dir = card.parent / "checkpoints" / "best" / str(record["step"])
    assert checkpoint_digest(step_dir) == record["sha256"], card.parent
