"""Collects the random-destination dataset on the default device(s) and summarises it.

    python -m experiments.collect_data --preset paper|quick|test [--workdir DIR]
        [--dataset PATH] [--data.n_trajectories=...] [--data.stiffness_scale=0.5,2]

Writes the dataset (default ``DIR/dataset``; rerunning resumes an interrupted one),
``DIR/collect_<preset>.json``, ``DIR/coverage_<preset>.png`` and ``DIR/config.json``
(:func:`dlom_jax.data.summary.collect_and_summarise`).
"""

from __future__ import annotations

from pathlib import Path

from dlom_jax import cli
from dlom_jax.data.summary import collect_and_summarise
from dlom_jax.utils import enable_compilation_cache, mjx_xla_flags


def main(argv=None) -> None:
  mjx_xla_flags()
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=cli.dataset_flags)
  enable_compilation_cache()
  workdir = Path(args.workdir or f"runs/collect_{cfg.name}")
  summary = collect_and_summarise(cfg, workdir, args.dataset, progress=not args.no_progress)
  t, d = summary["timing_s"], summary["dataset"]
  print(f"{d['n_trajectories']} trajectories x {d['n_steps']} steps ({d['n_unstable']} unstable) "
        f"in {t['total_wall_including_compile']:.1f} s, of which compile {t['compile']:.1f} s; "
        f"wrote {workdir}")


if __name__ == "__main__":
  main()
