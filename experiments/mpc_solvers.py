"""MPC solvers at several step budgets, compared at equal compute (issue: solvers that converge).

    python -m experiments.mpc_solvers --preset paper --tasks results/tasks_paper.npz \\
        --static-transformers pretrained/static [--workdir DIR] [--latency-only | --finished-only]
        [--control.study.grid=adam:0.01@2,levenberg_marquardt:0.001@1,mppi:0.3@2] ...

Runs every strategy of ``control.study.strategies`` under every grid point of
``control.study.grid`` on the task file's suites in the MJX simulator, one compiled program
for all points, and writes ``DIR/mpc_solvers.json`` (``runs``: per point and strategy, the
solve latency for one task and the success on each suite) and ``DIR/mpc_solvers.png``
(:func:`dlom_jax.control.solver_study.solver_study`). A run stopped by a time limit resumes
where it stopped; ``--finished-only`` writes the two files from the points it finished,
running nothing. ``--latency-only`` measures the solve latency alone
(``DIR/latency.json``) with XLA's GEMM autotuning, which the episodes' process turns off to
shorten the MJX compile; run it first, in its own process, on the same device.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dlom_jax import cli
from dlom_jax.control.solver_study import solver_study
from dlom_jax.utils import enable_compilation_cache, mjx_xla_flags


def _flags(parser: argparse.ArgumentParser) -> None:
  cli.model_flags(parser)
  cli.tasks_flag(parser)
  parser.add_argument("--latency-only", action="store_true",
                      help="measure the solve latency alone (DIR/latency.json), no episodes")
  parser.add_argument("--finished-only", action="store_true",
                      help="run nothing: write DIR/mpc_solvers.json and .png from the points "
                           "a stopped run finished, the others listed as not run")


def main(argv=None) -> None:
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=_flags)
  cli.require_tasks(args)
  if args.latency_only and args.finished_only:
    raise SystemExit("--latency-only measures, --finished-only runs nothing: name one")
  if not args.latency_only:
    mjx_xla_flags()
  enable_compilation_cache()
  workdir = Path(args.workdir or f"runs/mpc_solvers_{cfg.name}")
  out = solver_study(cfg, workdir, args.tasks, args.transformers, args.dynamics,
                     args.static_transformers, episodes=not args.latency_only,
                     finished_only=args.finished_only)
  if args.latency_only:
    print(f"wrote {workdir / 'latency.json'}")
    return
  for run in out["runs"]:
    if run.get("strategy"):
      cells = ", ".join(f"{s} large {run[s]['large']['success_rate']:.1%} "
                        f"(held {run[s]['large']['held_success_rate']:.1%})"
                        for s in out["suites"] if s in run and "large" in run[s])
      print(f"{run['solver']}@{run['budget']} {run['strategy']}: "
            f"{run['ms_per_control_step_one_task']:.1f} ms for one task; {cells}")
  for point in out["skipped"]:
    print(f"{point['solver']}@{point['budget']}: {point['why']}")
  print(f"wrote {workdir / 'mpc_solvers.json'}")


if __name__ == "__main__":
  main()
