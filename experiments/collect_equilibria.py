"""Collects the equilibrium dataset (settled states, for the static P2FT and F2PT).

    python -m experiments.collect_equilibria --preset paper|quick|test [--workdir DIR]
        [--dataset PATH] [--tasks results/tasks_paper.npz] [--equilibria.n_equilibria=...]

Writes the dataset (default ``DIR/equilibria``; rerunning resumes an interrupted one),
``DIR/equilibria_<preset>.json`` (count, time, coverage, and with ``--tasks`` how well it
covers the wrenches the planner visits on those suites) and ``DIR/equilibria_<preset>.png``
(:func:`dlom_jax.data.summary.collect_equilibria_and_summarise`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dlom_jax import cli
from dlom_jax.data.summary import collect_equilibria_and_summarise
from dlom_jax.utils import enable_compilation_cache, mjx_xla_flags


def _flags(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--dataset", default=None,
                      help="where the equilibria go (default WORKDIR/equilibria)")
  cli.tasks_flag(parser)
  parser.add_argument("--no-progress", action="store_true", help="hide progress bars")


def main(argv=None) -> None:
  mjx_xla_flags()
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=_flags)
  enable_compilation_cache()
  workdir = Path(args.workdir or f"runs/equilibria_{cfg.name}")
  s = collect_equilibria_and_summarise(cfg, workdir, args.dataset, args.tasks,
                                       progress=not args.no_progress)
  t = s["timing_s"]
  print(f"{s['n_valid']} of {s['n_equilibria']} equilibria settled and stable in "
        f"{t['total_wall_including_compile']:.1f} s, of which compile {t['compile']:.1f} s; "
        f"wrote {workdir}")


if __name__ == "__main__":
  main()
