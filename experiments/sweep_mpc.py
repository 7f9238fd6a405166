"""A grid of MPC hyperparameters x tasks, as one vmapped program in the simulator.

    python -m experiments.sweep_mpc --preset paper|quick|test [--workdir DIR]
        [--transformers DIR] [--dynamics DIR] [--tasks FILE]
        [--control.sweep_learning_rates=0.2,0.5] [--control.sweep_suite=extended] ...

Every combination of the ``control.sweep_*`` lists on every task of
``control.sweep_suite`` (:func:`dlom_jax.control.sweep.sweep`); writes
``DIR/sweep_mpc.json``, ``DIR/sweep_mpc.md`` and ``DIR/sweep_mpc.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dlom_jax import cli
from dlom_jax.control.sweep import sweep
from dlom_jax.utils import enable_compilation_cache, mjx_xla_flags


def _flags(parser: argparse.ArgumentParser) -> None:
  cli.model_flags(parser, static=False)
  cli.tasks_flag(parser)


def main(argv=None) -> None:
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=_flags)
  mjx_xla_flags()
  enable_compilation_cache()
  workdir = Path(args.workdir or f"runs/sweep_mpc_{cfg.name}")
  results = sweep(cfg, workdir, args.transformers, args.dynamics,
                  args.tasks)
  t = results["timing"]
  print(f"{results['n_settings']} settings x {results['n_tasks']} tasks in {t['wall_s']:.1f} s "
        f"(compile included); best: {results['rows'][0]['label']}")
  print(f"wrote {workdir / 'sweep_mpc.json'}")


if __name__ == "__main__":
  main()
