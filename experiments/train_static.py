"""Trains P2FT and F2PT on static equilibria and measures them three ways.

    python -m experiments.train_static --preset paper|quick|test [--workdir DIR]
        --equilibria PATH [--tasks results/tasks_paper.npz] [--dataset PATH]
        [--moving-models pretrained/transformers] [--statics.train.steps=...]

Trains ``statics.models`` on the equilibrium dataset at ``--equilibria`` (from
``experiments.collect_equilibria``), keeps each best checkpoint under ``DIR/<model>/``
and writes ``DIR/transformers_static.json`` with the errors on the held-out equilibria,
the task suites' equilibria (``--tasks``) and the trajectory dataset's test split
(``--dataset``), beside the moving-data models (``--moving-models``) and the exact map
(:func:`dlom_jax.train.static.train_static`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dlom_jax import cli
from dlom_jax.train.static import train_static
from dlom_jax.utils import enable_compilation_cache


def _flags(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--equilibria", required=True, help="the equilibrium dataset")
  cli.tasks_flag(parser)
  parser.add_argument("--dataset", default=None,
                      help="a trajectory dataset: its test split is the paper's measure")
  parser.add_argument("--moving-models", default=None,
                      help="directory with the moving-data p2ft/ and f2pt/, for comparison")
  parser.add_argument("--no-progress", action="store_true", help="hide progress bars")


def main(argv=None) -> None:
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=_flags)
  enable_compilation_cache()
  workdir = Path(args.workdir or f"runs/static_{cfg.name}")
  results = train_static(cfg, workdir, args.equilibria, args.tasks, args.dataset,
                         args.moving_models, progress=not args.no_progress)
  for name, r in results["models"].items():
    held = r.get("heldout_equilibria", {})
    err = held.get("keypoint_error_mm", held.get("mae"))
    print(f"{name}: held-out equilibria {err}")
  print(f"wrote {workdir / 'transformers_static.json'}")


if __name__ == "__main__":
  main()
