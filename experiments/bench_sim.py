"""Simulator throughput: MJX on the default backend against multithreaded C MuJoCo.

    python -m experiments.bench_sim --preset paper [--workdir results]

Writes ``bench_sim.json`` (:func:`dlom_jax.sim.bench.bench_sim`).
"""

from __future__ import annotations

from pathlib import Path

from dlom_jax import cli
from dlom_jax.sim.bench import bench_sim
from dlom_jax.utils import enable_compilation_cache


def main(argv=None):
  cfg, args = cli.parse(__doc__.splitlines()[0], argv, default_workdir="runs/bench_sim")
  enable_compilation_cache()
  workdir = Path(args.workdir)
  cli.write_config(cfg, workdir)
  bench_sim(cfg, workdir)


if __name__ == "__main__":
  main()
