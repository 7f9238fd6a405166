"""Trains and evaluates the representation transformers (P2FT, F2PT and the alternatives).

    python -m experiments.train_transformers --preset paper|quick|test [--workdir DIR]
        [--dataset PATH] [--transformers.train.steps=...]

Uses the dataset at ``--dataset`` (default ``DIR/dataset``, collected there first if it
does not exist; a named path must hold one). Writes the checkpoints under
``DIR/<model>/``, ``DIR/transformers.json`` and ``DIR/transformers_cases.png``
(:func:`dlom_jax.train.representation.train_and_evaluate`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dlom_jax import cli
from dlom_jax.train.representation import train_and_evaluate
from dlom_jax.utils import enable_compilation_cache


def main(argv=None) -> None:
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=cli.dataset_flags)
  enable_compilation_cache()
  workdir = Path(args.workdir or f"runs/transformers_{cfg.name}")
  results = train_and_evaluate(cfg, workdir, args.dataset, progress=not args.no_progress)
  for name, r in results["models"].items():
    err = r.get("mae") or r.get("keypoint_error_mm")
    print(f"{name}: test error {np.round(err, 6).tolist()}, "
          f"{r['inference']['default_device']['median_ms']:.3f} ms "
          f"({r['inference']['default_device']['platform']}), "
          f"{r['inference']['cpu']['median_ms']:.3f} ms (cpu)")
  print(f"wrote {workdir / 'transformers.json'}")


if __name__ == "__main__":
  main()
