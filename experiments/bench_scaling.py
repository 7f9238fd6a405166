"""Scaling over the devices of one host: data collection, the MPC sweep, training.

    python -m experiments.bench_scaling --preset paper|quick|test [--workdir DIR]
        [--parts collect,sweep,train] [--transformers DIR] [--dynamics DIR] [--tasks FILE]
        [--dataset PATH] [--model ea_pe_gat] [--bench.scaling_device_counts=1,8]
        [--bench.scaling_data_factor=8] [--bench.scaling_train_steps=500] ...

Runs each part on the first n = 1, 2, 4, ... local devices in one process and writes
``DIR/scaling.json`` and ``DIR/scaling.png`` (:func:`dlom_jax.scaling.bench_scaling`).
On a CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` stands in for devices.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dlom_jax import cli
from dlom_jax.models import dynamics
from dlom_jax.scaling import PARTS, bench_scaling
from dlom_jax.utils import enable_compilation_cache, mjx_xla_flags


def _flags(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--parts", default=",".join(PARTS),
                      help=f"comma-separated parts to run (default: {','.join(PARTS)})")
  cli.model_flags(parser, static=False)
  cli.tasks_flag(parser)
  parser.add_argument("--model", default="ea_pe_gat", choices=dynamics.NAMES,
                      help="the dynamics model whose training is timed")
  cli.dataset_flags(parser)


def main(argv=None) -> None:
  mjx_xla_flags()
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=_flags)
  enable_compilation_cache()
  workdir = Path(args.workdir or f"runs/scaling_{cfg.name}")
  parts = tuple(p.strip() for p in args.parts.split(",") if p.strip())
  summary = bench_scaling(cfg, workdir, parts, args.transformers, args.dynamics,
                          args.tasks, args.dataset, args.model,
                          progress=not args.no_progress)
  for name, part in summary["parts"].items():
    print(f"{name} (efficiency against n = 1):")
    for r in part["runs"]:
      eff = "–" if r["efficiency"] is None else f"{r['efficiency']:.2f}"
      compile_s = "–" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
      steady = "–" if r["steady_s"] is None else f"{r['steady_s']:.2f}"
      print(f"  n={r['n']}: compile {compile_s} s, steady {steady} s, efficiency {eff}")
  print(f"wrote {workdir / 'scaling.json'} and {workdir / 'scaling.png'}")


if __name__ == "__main__":
  main()
