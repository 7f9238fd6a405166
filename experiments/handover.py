"""Policy first, MPC to finish: the committed PPO policy drives the rod, then an MPC strategy
takes over from where it left it, beside the policy alone and the MPC alone.

    python -m experiments.handover --preset paper --tasks results/tasks_paper.npz \\
        --policy pretrained/ppo [--workdir DIR] [--control.handover.steps=100]
        [--control.handover.strategy=p_mpc_short] [--control.hold_tol=0.005] ...

Writes ``DIR/handover.json`` (``rows``: each strategy's summaries per suite and each task's
outcome) and ``DIR/config.json`` (:func:`dlom_jax.control.handover.handover_study`). The
MPC parts resume where a time limit stopped them. Needs the ``rl`` extra (brax).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dlom_jax import cli
from dlom_jax.utils import enable_compilation_cache, mjx_xla_flags


def _flags(parser: argparse.ArgumentParser) -> None:
  cli.model_flags(parser)
  cli.tasks_flag(parser)
  parser.add_argument("--policy", required=True, metavar="RUN",
                      help="the PPO run whose newest checkpoint drives first (RUN/checkpoints/, "
                           "e.g. pretrained/ppo)")


def main(argv=None) -> None:
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=_flags)
  cli.require_tasks(args)
  mjx_xla_flags()
  enable_compilation_cache()
  from dlom_jax.control.handover import handover_study

  workdir = Path(args.workdir or f"runs/handover_{cfg.name}")
  results = handover_study(cfg, workdir, args.tasks, args.policy, args.transformers,
                           args.dynamics, args.static_transformers)
  for row in results["rows"]:
    for suite in results["suites"]:
      large = row[suite].get("large")
      if large:
        median = large["final_rmse_mm_median"]  # None where every episode was unstable
        print(f"{row['strategy']} {suite} large: success {large['success_rate']:.3f}, held "
              f"{large['held_success_rate']:.3f}, final RMSE median "
              + ("n/a" if median is None else f"{median:.2f} mm"))
  print(f"wrote {workdir / 'handover.json'}")


if __name__ == "__main__":
  main()
