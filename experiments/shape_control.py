"""The shape-control benchmark: Hybrid against position-only MPC (the paper's Table I).

    python -m experiments.shape_control --preset paper|quick|test [--workdir DIR]
        [--transformers DIR] [--dynamics DIR] [--tasks FILE] [--no-bench | --bench-only]
        [--no-animation]
        [--control.strategies=hybrid,p_mpc] [--control.optimizer=adam] ...

Runs every strategy of ``control.strategies`` on both task suites in the MJX simulator
and writes ``DIR/shape_control.json`` with its figures
(:func:`dlom_jax.control.benchmark.shape_control`). The models default to the committed
``pretrained/`` ones for the paper preset and ``runs/<preset>/...`` for the others; the
task file defaults to ``DIR/tasks.npz``, drawn there if missing. A ``--tasks`` path
that does not exist is an error, not a new draw.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dlom_jax import cli
from dlom_jax.control.benchmark import shape_control
from dlom_jax.utils import enable_compilation_cache, mjx_xla_flags


def _flags(parser: argparse.ArgumentParser) -> None:
  cli.model_flags(parser)
  cli.tasks_flag(parser)
  parser.add_argument("--no-bench", action="store_true",
                      help="skip the MPC latency benchmark (an earlier call's result is kept)")
  parser.add_argument("--no-animation", action="store_true",
                      help="draw no shape_control_<strategy>.gif (the figures are drawn)")
  parser.add_argument("--bench-only", action="store_true",
                      help="measure the MPC latency only, without running the episodes "
                      "(and with XLA's GEMM autotuning, which runs with episodes turn off "
                      "to shorten the MJX compiles)")


def main(argv=None) -> None:
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=_flags)
  if args.no_bench and args.bench_only:
    raise SystemExit("--no-bench and --bench-only exclude each other")
  if not args.bench_only:
    # The latency alone compiles no MJX program, so XLA keeps its GEMM autotuning, as a
    # controller that compiles only its solve would.
    mjx_xla_flags()
  enable_compilation_cache()
  workdir = Path(args.workdir or f"runs/shape_control_{cfg.name}")
  results = shape_control(cfg, workdir, args.transformers, args.dynamics,
                          args.tasks, bench=not args.no_bench,
                          episodes=not args.bench_only, static_dir=args.static_transformers,
                          animate=not args.no_animation)
  if args.bench_only:
    print(f"wrote {workdir / 'shape_control_latency.json'}")
    return
  for label, row in results["table"].items():
    print(f"{label}: ours {row['ours']}, paper {row['paper']}")
  print(f"wrote {workdir / 'shape_control.json'}")


if __name__ == "__main__":
  main()
