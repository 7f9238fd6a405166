"""The property ablation keeps the rods a cut-off run finished."""

import json

import pytest

from dlom_jax.config import apply_overrides, get_preset, to_dict


def test_ablation_keeps_finished_rods_and_trains_the_rest_in_order(tmp_path, monkeypatch):
  from dlom_jax.train import ablation as ab
  trained = []

  def fake_train(cfg, run, *args, **kwargs):
    trained.append(run.name)
    raise RuntimeError("stop after the first rod to train")  # cut off mid-run
  monkeypatch.setattr(ab, "train_all", fake_train)
  collected = []
  monkeypatch.setattr(ab, "collect", lambda cfg, path, **k: collected.append(path.parent.name))
  cfg, models = get_preset("test"), ("ea_pe_gat", "ea_gat")
  done = {"varied": {"mean_rmse_mm": {"ea_pe_gat": 1.0, "ea_gat": 2.0}}}
  (tmp_path / "property_ablation.json").write_text(json.dumps(
      {"preset": "test", "scale": [0.5, 2.0], "models": list(models), "config": to_dict(cfg),
       "datasets": done}))
  out = ab.ablate(cfg, tmp_path, (0.5, 2.0), models, progress=False, datasets=("varied",))
  assert out["datasets"] == done and trained == []
  # Asking for both, repeated: the finished rod is kept and only the other one trains.
  with pytest.raises(RuntimeError, match="stop after"):
    ab.ablate(cfg, tmp_path, (0.5, 2.0), models, progress=False,
              datasets=("varied", "nominal", "nominal"))
  assert trained == ["nominal"]
  assert collected == ["nominal"]  # its dataset is collected before training
  # Another training budget or scale is another ablation, whose results would replace
  # these: refused before any training, and the file is left as it was.
  before = (tmp_path / "property_ablation.json").read_text()
  with pytest.raises(ValueError, match=r"holds another ablation \(1 difference\(s\), first: "
                                       r"config.dynamics.train.steps"):
    ab.ablate(apply_overrides(cfg, ["--dynamics.train.steps=500"]).validate(), tmp_path,
              (0.5, 2.0), models, progress=False, datasets=("varied",))
  with pytest.raises(ValueError, match="first: scale"):
    ab.ablate(cfg, tmp_path, (0.25, 4.0), models, progress=False, datasets=("varied",))
  assert trained == ["nominal"] and (tmp_path / "property_ablation.json").read_text() == before
  with pytest.raises(ValueError, match="stiff"):
    ab.ablate(cfg, tmp_path, (0.5, 2.0), ("ea_pe_gat",), datasets=("stiff",))
  # A bad scale or model is named before the nominal rod is trained, not after.
  with pytest.raises(ValueError, match=r"scale=\(2.0,\): need two positive multipliers"):
    ab.ablate(cfg, tmp_path / "new", (2.0,), models, datasets=("nominal", "varied"))
  with pytest.raises(ValueError, match="gcn"):
    ab.ablate(cfg, tmp_path / "new", (0.5, 2.0), ("ea_pe_gat", "gcn"),
              datasets=("nominal", "varied"))
  assert trained == ["nominal"] and collected == ["nominal"]


def test_a_finished_rod_survives_a_run_that_asks_for_the_other(tmp_path, monkeypatch):
  from dlom_jax.train import ablation as ab
  monkeypatch.setattr(ab, "train_all", lambda *a, **k: {
      "models": {"ea_pe_gat": {"best_val_loss": 3e-4}, "ea_gat": {"best_val_loss": 4e-4}}})
  monkeypatch.setattr(ab, "collect", lambda *a, **k: None)
  monkeypatch.setattr(ab, "evaluate_prediction", lambda *a, **k: {
      "models": {"ea_pe_gat": {"rmse_mm": [1.0, 3.0]}, "ea_gat": {"rmse_mm": [2.0, 2.0]}}})
  cfg, models = get_preset("test"), ("ea_pe_gat", "ea_gat")
  nominal = {"mean_rmse_mm": {"ea_pe_gat": 1.0, "ea_gat": 1.0}}
  (tmp_path / "property_ablation.json").write_text(json.dumps(
      {"preset": "test", "scale": [0.5, 2.0], "models": list(models), "config": to_dict(cfg),
       "datasets": {"nominal": nominal}}))
  out = ab.ablate(cfg, tmp_path, (0.5, 2.0), models, progress=False, datasets=("varied",))
  saved = json.loads((tmp_path / "property_ablation.json").read_text())
  assert saved["datasets"]["nominal"] == nominal  # not dropped by the run for the other rod
  assert out["datasets"]["varied"]["ea_pe_gat_over_ea_gat"] == pytest.approx(1.0)
  assert saved["datasets"]["varied"]["best_val_loss"] == {"ea_pe_gat": 3e-4, "ea_gat": 4e-4}
