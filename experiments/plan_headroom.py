"""How far the MPC's plans could get from where a Table I run's closed loop stalled.

    python -m experiments.plan_headroom extract --resume RUN/episodes_h50.resume.npz \\
        --tasks results/tasks_paper.npz [--setting 0] [--suite paper] --states FILE
    python -m experiments.plan_headroom starts --tasks results/tasks_paper.npz \\
        [--suite paper] --states FILE
    python -m experiments.plan_headroom --preset paper --states FILE [--workdir DIR]
        [--solvers sgd:0.1,sgd:1,adam:0.01] [--steps 100 | --loop 50]

``extract`` keeps the MPC's last state in each failed episode of a finished Table I
program, ``starts`` the tasks' starts; the third form solves those states' next control
step again with each solver (``plan_headroom.json``), or with ``--loop K`` runs K control
steps of the MPC with the learned model as the plant (``model_loop.json``). See
:mod:`dlom_jax.control.headroom`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dlom_jax import cli
from dlom_jax.control import headroom
from dlom_jax.utils import enable_compilation_cache


def _flags(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--states", required=True, help="states file (written by extract)")
  parser.add_argument("--solvers", default="sgd:0.1,sgd:1,adam:0.01",
                      help="optimizer:learning_rate, comma-separated")
  parser.add_argument("--steps", type=int, default=None,
                      help="gradient steps per solver (default 100; not with --loop)")
  parser.add_argument("--loop", type=int, default=0,
                      help="instead: this many control steps of the MPC (control.grad_steps "
                      "per step) with the learned model as the plant; writes model_loop.*")
  parser.add_argument("--dynamics", default=None, help="directory with ea_pe_gat/")


def _extract_flags(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--resume", required=True, help="a finished program's resume file")
  parser.add_argument("--tasks", required=True, help="the task file of its run")
  parser.add_argument("--setting", type=int, default=0, help="row of the program (0: hybrid)")
  parser.add_argument("--suite", default="paper")
  parser.add_argument("--states", required=True, help="where to write the states file")


def _starts_flags(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--tasks", required=True, help="a task file")
  parser.add_argument("--suite", default="paper")
  parser.add_argument("--states", required=True, help="where to write the states file")


def main(argv=None) -> None:
  argv = list(sys.argv[1:] if argv is None else argv)
  enable_compilation_cache()
  if argv[:1] == ["starts"]:
    cfg, args = cli.parse(__doc__, argv[1:], default_preset="paper", add_arguments=_starts_flags,
                          subcommand="starts")
    if args.workdir is not None:  # the states file is its one output
      raise SystemExit(f"starts: --workdir {args.workdir} is not used; --states names the output")
    states = headroom.write_start_states(cfg, args.tasks, args.states, args.suite)
    print(f"wrote {args.states}: the starts of {len(states['task'])} tasks")
    return
  if argv[:1] == ["extract"]:
    cfg, args = cli.parse(__doc__, argv[1:], default_preset="paper",
                          add_arguments=_extract_flags, subcommand="extract")
    if args.workdir is not None:  # the states file is its one output
      raise SystemExit(f"extract: --workdir {args.workdir} is not used; --states names the output")
    states = headroom.write_stalled_states(cfg, args.resume, args.tasks, args.states,
                                           args.setting, args.suite)
    print(f"wrote {args.states}: {len(states['task'])} failed episodes")
    return
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=_flags,
                        usage="%(prog)s {extract,starts} ... | %(prog)s --states FILE "
                        "[--solvers S] [--steps N | --loop K] [flags]")
  if args.loop and args.steps is not None:
    raise SystemExit(f"--steps={args.steps} with --loop={args.loop}: the loop takes "
                     "control.grad_steps per control step; give one of the two")
  args.steps = 100 if args.steps is None else args.steps
  if args.steps < 1 or args.loop < 0:
    raise SystemExit(f"--steps={args.steps}, --loop={args.loop}: need steps >= 1, loop >= 0")
  workdir = Path(args.workdir or f"runs/plan_headroom_{cfg.name}")
  solvers = headroom.parse_solvers(args.solvers)
  if args.loop:
    result = headroom.write_model_loop(cfg, args.states, workdir, solvers, args.loop,
                                       args.dynamics)
    for key, row in result["solvers"].items():
      med = row["median_rmse_mm"]
      print(f"{key}: median RMSE {med['0']:.1f} mm at the start, {med[str(args.loop)]:.1f} mm "
            f"after {args.loop} control steps; {row['episodes_below_success_tol'][str(args.loop)]}"
            f" of {result['episodes']} below the success threshold")
    print(f"wrote {workdir / 'model_loop.json'}")
    return
  result = headroom.write_headroom(cfg, args.states, workdir, solvers, args.steps, args.dynamics)
  for key, row in result["solvers"].items():
    med = row["median_plan_rmse_mm"]
    print(f"{key}: median plan RMSE {med['0']:.1f} mm at the start, "
          f"{med[str(args.steps)]:.1f} mm after {args.steps} steps; "
          f"{max(row['episodes_below_success_tol'].values())} of {result['episodes']} "
          "episodes below the success threshold")
  print(f"wrote {workdir / 'plan_headroom.json'}")


if __name__ == "__main__":
  main()
