"""Short simulator demo: move the end-effector, watch shapes and the clamp wrench.

    python -m experiments.sim_demo --preset quick [--workdir runs/sim_demo]

Writes ``sim_demo.json`` and ``sim_demo.png`` to the workdir (:func:`dlom_jax.sim.demo.sim_demo`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dlom_jax import cli
from dlom_jax.sim.demo import sim_demo
from dlom_jax.utils import enable_compilation_cache


def main(argv=None):
  cfg, args = cli.parse(__doc__.splitlines()[0], argv, default_preset="quick",
                        default_workdir="runs/sim_demo")
  enable_compilation_cache()
  workdir = Path(args.workdir)
  cli.write_config(cfg, workdir)
  summary = sim_demo(cfg, workdir)
  print(f"rolled out {summary['control_steps']} control steps on 3 rods in "
        f"{summary['rollout_s'] * 1e3:.1f} ms (first call with compile: "
        f"{summary['compile_and_first_run_s']:.1f} s)")
  print(f"final wrench [Fx, Fy, Mz] per rod: {np.round(summary['final_wrench'], 5).tolist()}")
  print("after the end-effector stops the rod still creeps "
        f"{summary['creep_after_stop_mm']:.1f} mm before it settles; outputs in {workdir}/")


if __name__ == "__main__":
  main()
