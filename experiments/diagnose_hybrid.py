"""What stops the force-space planner's failed episodes in a finished Table I run.

    python -m experiments.diagnose_hybrid --results RUN/shape_control.json \\
        --tasks results/tasks_paper.npz [--transformers DIR] [--static-transformers DIR] \\
        [--preset paper] [--workdir DIR]

Writes ``DIR/hybrid_failures.json`` (default: beside the results): for each failed large
task of every Hybrid setting, whether the MPC's own plans predicted the failure, how far
the planner's waypoints lie from the exact equilibria, how many are infeasible, and
whether position-only MPC with the same solver solved the task
(:func:`dlom_jax.control.diagnose.hybrid_failures`). Runs on a CPU in seconds.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dlom_jax import cli
from dlom_jax.control import diagnose, tasks as tasks_lib
from dlom_jax.utils import provenance, write_json


def _flags(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--results", required=True, help="a finished run's shape_control.json")
  cli.tasks_flag(parser)
  parser.add_argument("--transformers", default=None,
                      help="the moving-data P2FT/F2PT (default: those the results record, "
                      "else the preset's: pretrained/transformers for paper, "
                      "runs/PRESET/transformers otherwise)")
  parser.add_argument("--static-transformers", default=None,
                      help="the equilibrium-trained P2FT/F2PT, for hybrid_static rows "
                      "(default: those the results record)")


def main(argv=None) -> None:
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=_flags)
  results_path = Path(args.results)
  if args.tasks is None:
    raise SystemExit("--tasks: name the task file the results ran")
  from dlom_jax.control.benchmark import (SHAPE_CONTROL_KIND, default_model_dirs,
                                          is_shape_control)

  results = cli.read_results("--results", results_path, is_shape_control, SHAPE_CONTROL_KIND)
  planners = diagnose.load_planners(cfg.sim, *diagnose.model_dirs(
      results, args.transformers, args.static_transformers, default_model_dirs(cfg.name)[0]))
  out = diagnose.hybrid_failures(results, tasks_lib.load_suites(args.tasks, cfg), cfg.sim,
                                 planners)
  out["provenance"] = provenance()
  workdir = Path(args.workdir) if args.workdir else results_path.parent
  write_json(workdir / "hybrid_failures.json", out)
  for suite, rows in out["suites"].items():
    for label, row in rows.items():
      print(f"{suite} {label}: {row['failed_large']} of {row['large_tasks']} large failed; "
            f"plans predicted {row['cause_plan']}, model {row['cause_model']}; "
            f"{row['with_infeasible_waypoint']} with an infeasible waypoint, "
            f"{row['outside_trained_range']} outside the maps' trained range; "
            f"{row['reference']} solved {row['reference_solved']}")
  print(f"wrote {workdir / 'hybrid_failures.json'}")


if __name__ == "__main__":
  main()
