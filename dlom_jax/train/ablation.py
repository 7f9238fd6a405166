"""Ablation: does the property extractor (the GRU) help once the rod's properties vary?

The paper's dataset has one rod, so a model cannot gain from identifying stiffness or
damping from the history. :func:`ablate` trains the same models on two datasets that
differ only in ``data.stiffness_scale`` and ``data.damping_scale`` (the nominal rod, and
per-trajectory multipliers log-uniform in ``scale``), evaluates each on its own test
split and writes ``property_ablation.json`` with the ratio of the models' multi-step
RMSE on both. If the property extractor matters, EA-PE-GAT's advantage over EA-GAT grows
on the varied data. ``python -m experiments.ablate_properties`` is its command line.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from dlom_jax import config as config_lib
from dlom_jax.data import collect
from dlom_jax.train.dynamics import evaluate_prediction, train_all
from dlom_jax.utils import differences, provenance, write_json


DATASETS = ("nominal", "varied")


def ablate(cfg: config_lib.Config, workdir: str | Path, scale: tuple[float, float],
           models: tuple[str, ...], progress: bool = True,
           datasets: tuple[str, ...] = DATASETS) -> dict:
  """Trains and evaluates ``models`` on each of ``datasets`` (in that order), writing
  ``property_ablation.json`` after each; a dataset already in it is not run again."""
  workdir = Path(workdir)
  unknown = set(datasets) - set(DATASETS)
  if unknown:
    raise ValueError(f"datasets {sorted(unknown)}: choose from {DATASETS}")
  if not (len(scale) == 2 and all(math.isfinite(v) and v > 0 for v in scale)
          and scale[0] <= scale[1]):
    raise ValueError(f"scale={tuple(scale)!r}: need two positive multipliers lo <= hi of the "
                     "varied rod's stiffness and damping")
  ranges = {"nominal": (1.0, 1.0), "varied": tuple(scale)}
  # Every rod's config is checked before the first is trained.
  configs = {name: config_lib.apply_overrides(cfg, [
      f"--data.stiffness_scale={ranges[name][0]},{ranges[name][1]}",
      f"--data.damping_scale={ranges[name][0]},{ranges[name][1]}",
      f"--dynamics.models={','.join(models)}"]).validate() for name in datasets}
  path = workdir / "property_ablation.json"
  resolved = config_lib.as_saved(cfg)
  results = {"provenance": provenance(), "preset": cfg.name, "scale": list(scale),
             "models": list(models), "config": resolved, "datasets": {}}
  if path.exists():  # a cut-off run of the same ablation keeps all its finished rods
    prev = json.loads(path.read_text())
    # The whole config too: another training budget or model size is another ablation,
    # whose results would replace these: refused, so nothing already written is lost.
    keys = ("preset", "scale", "models", "config")
    diffs = differences({k: prev.get(k) for k in keys}, {k: results[k] for k in keys})
    if diffs:
      raise ValueError(f"{path} holds another ablation ({len(diffs)} difference(s), first: "
                       f"{diffs[0]}); use another workdir, or move that file away")
    results["datasets"] = dict(prev["datasets"])
  for name in dict.fromkeys(datasets):  # in order, each once
    if name in results["datasets"]:
      continue
    c = configs[name]
    run = workdir / name
    # Each rod's dataset is this ablation's own: collected (or resumed) here first. collect
    # returns at once for a complete one; train_all then loads it (once, not twice).
    collect(c, run / "dataset", progress=progress)
    trained = train_all(c, run, run / "dataset", progress=progress)
    ev = evaluate_prediction(c, run, run / "dataset", progress=progress)
    mean = {m: sum(r["rmse_mm"]) / len(r["rmse_mm"]) for m, r in ev["models"].items()}
    entry = {"provenance": provenance(), "mean_rmse_mm": mean,
             "rmse_mm": {m: r["rmse_mm"] for m, r in ev["models"].items()},
             # The one-step validation loss at each model's best checkpoint (the training
             # summary in the rod's work directory is not kept with the results).
             "best_val_loss": {m: trained["models"][m]["best_val_loss"] for m in models}}
    if len(models) >= 2:
      entry[f"{models[0]}_over_{models[1]}"] = mean[models[0]] / mean[models[1]]
    results["datasets"][name] = entry
    write_json(path, results)
  return results
