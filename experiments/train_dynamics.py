"""Trains the dynamics models (EA-PE-GAT and its baselines) on the collected dataset.

    python -m experiments.train_dynamics --preset paper|quick|test [--model ea_pe_gat]
        [--workdir DIR] [--dataset PATH] [--dynamics.train.steps=...]

Without ``--model`` it trains every model in ``dynamics.models``, each under
``DIR/<model>/`` (resumed from there), and writes ``DIR/dynamics_training.json``
(:func:`dlom_jax.train.dynamics.train_all`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dlom_jax import cli
from dlom_jax.models import dynamics
from dlom_jax.train.dynamics import train_all
from dlom_jax.utils import enable_compilation_cache


def _flags(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--model", default=None, choices=dynamics.NAMES,
                      help="train only this model (default: all of dynamics.models)")
  cli.dataset_flags(parser)


def main(argv=None) -> None:
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=_flags)
  enable_compilation_cache()
  workdir = Path(args.workdir or f"runs/dynamics_{cfg.name}")
  models = (args.model,) if args.model else None
  summary = train_all(cfg, workdir, args.dataset, models, progress=not args.no_progress)
  for name, r in summary["models"].items():
    print(f"{name}: best val loss {r['best_val_loss']:.4g} at step {r['best_step']}, "
          f"{r['samples_per_s']:.0f} samples/s")


if __name__ == "__main__":
  main()
