"""Ablation: does the property extractor (the GRU) help once the rod's properties vary?

    python -m experiments.ablate_properties --preset paper|quick [--workdir DIR]
        [--scale=0.5,2] [--models=ea_pe_gat,ea_gat]

The paper's dataset has one rod, so a model cannot gain from identifying stiffness or
damping from the history. This trains the same models on two datasets that differ
only in ``data.stiffness_scale`` and ``data.damping_scale`` (the nominal rod, and
per-trajectory multipliers log-uniform in ``--scale``), evaluates each on its own
test split and writes ``DIR/property_ablation.json`` with the ratio of the models'
multi-step RMSE on both. If the property extractor matters, EA-PE-GAT's advantage
over EA-GAT grows on the varied data.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dlom_jax import cli, config as config_lib
from dlom_jax.utils import enable_compilation_cache, provenance, write_json
from experiments import eval_prediction, train_dynamics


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
  path = workdir / "property_ablation.json"
  results = {"provenance": provenance(), "preset": cfg.name, "scale": list(scale),
             "models": list(models), "datasets": {}}
  if path.exists():  # a cut-off run of the same ablation keeps all its finished rods
    prev = json.loads(path.read_text())
    if all(prev.get(k) == results[k] for k in ("preset", "scale", "models")):
      results["datasets"] = dict(prev["datasets"])
  ranges = {"nominal": (1.0, 1.0), "varied": tuple(scale)}
  for name in dict.fromkeys(datasets):  # in order, each once
    if name in results["datasets"]:
      continue
    lo_hi = ranges[name]
    c = config_lib.apply_overrides(cfg, [
        f"--data.stiffness_scale={lo_hi[0]},{lo_hi[1]}",
        f"--data.damping_scale={lo_hi[0]},{lo_hi[1]}",
        f"--dynamics.models={','.join(models)}"]).validate()
    run = workdir / name
    train_dynamics.train_all(c, run, run / "dataset", progress=progress)
    ev = eval_prediction.evaluate(c, run, run / "dataset", progress=progress)
    mean = {m: sum(r["rmse_mm"]) / len(r["rmse_mm"]) for m, r in ev["models"].items()}
    entry = {"provenance": provenance(), "mean_rmse_mm": mean,
             "rmse_mm": {m: r["rmse_mm"] for m, r in ev["models"].items()}}
    if len(models) >= 2:
      entry[f"{models[0]}_over_{models[1]}"] = mean[models[0]] / mean[models[1]]
    results["datasets"][name] = entry
    write_json(path, results)
  return results


def _flags(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--scale", default="0.5,2", help="lo,hi multipliers of the varied rod")
  parser.add_argument("--models", default="ea_pe_gat,ea_gat")
  parser.add_argument("--datasets", default=",".join(DATASETS),
                      help="which rods, in this order (a cut-off run keeps the finished ones)")
  parser.add_argument("--no-progress", action="store_true")


def main(argv=None) -> None:
  cfg, args = cli.parse(__doc__, argv, default_preset="quick", add_arguments=_flags)
  enable_compilation_cache()
  workdir = Path(args.workdir or f"runs/property_ablation_{cfg.name}")
  scale = tuple(float(x) for x in args.scale.split(","))
  results = ablate(cfg, workdir, scale, tuple(args.models.split(",")),
                   progress=not args.no_progress, datasets=tuple(args.datasets.split(",")))
  for name, entry in results["datasets"].items():
    print(name, {k: round(v, 4) for k, v in entry["mean_rmse_mm"].items()},
          {k: round(v, 3) for k, v in entry.items() if "_over_" in k})
  print(f"wrote {workdir / 'property_ablation.json'}")


if __name__ == "__main__":
  main()
