"""The property ablation keeps the rods a cut-off run finished."""

import json

import pytest

from dlom_jax.config import get_preset


def test_ablation_skips_finished_rods_and_refuses_unknown_ones(tmp_path, monkeypatch):
  from experiments import ablate_properties as ab

  def no_training(*args, **kwargs):
    raise AssertionError("a finished rod was trained again")
  monkeypatch.setattr(ab.train_dynamics, "train_all", no_training)
  cfg = get_preset("test")
  done = {"varied": {"mean_rmse_mm": {"ea_pe_gat": 1.0, "ea_gat": 2.0}}}
  (tmp_path / "property_ablation.json").write_text(json.dumps(
      {"scale": [0.5, 2.0], "models": ["ea_pe_gat", "ea_gat"], "datasets": done}))
  out = ab.ablate(cfg, tmp_path, (0.5, 2.0), ("ea_pe_gat", "ea_gat"), progress=False,
                  datasets=("varied",))
  assert out["datasets"] == done
  with pytest.raises(AssertionError, match="trained again"):  # another scale: not the same run
    ab.ablate(cfg, tmp_path, (0.25, 4.0), ("ea_pe_gat", "ea_gat"), progress=False,
              datasets=("varied",))
  with pytest.raises(ValueError, match="stiff"):
    ab.ablate(cfg, tmp_path, (0.5, 2.0), ("ea_pe_gat",), datasets=("stiff",))
