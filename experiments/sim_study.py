"""Evidence for the simulator's timestep and integrator, and the rod's settling time.

    python -m experiments.sim_study --preset paper [--workdir results]

Runs in C MuJoCo on the CPU and writes ``sim_study.json``
(:func:`dlom_jax.sim.study.sim_study`).
"""

from __future__ import annotations

from pathlib import Path

from dlom_jax import cli
from dlom_jax.sim.study import sim_study


def main(argv=None):
  cfg, args = cli.parse(__doc__.splitlines()[0], argv, default_workdir="runs/sim_study")
  sim_study(cfg, Path(args.workdir))


if __name__ == "__main__":
  main()
