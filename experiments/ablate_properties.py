"""Ablation: does the property extractor (the GRU) help once the rod's properties vary?

    python -m experiments.ablate_properties --preset paper|quick [--workdir DIR]
        [--scale=0.5,2] [--models=ea_pe_gat,ea_gat] [--datasets=varied,nominal]

Trains the models on the nominal rod and on rods whose stiffness and damping vary per
trajectory, and writes ``DIR/property_ablation.json``
(:func:`dlom_jax.train.ablation.ablate`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dlom_jax import cli
from dlom_jax.train.ablation import DATASETS, ablate
from dlom_jax.utils import enable_compilation_cache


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
