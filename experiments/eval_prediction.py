"""Multi-step prediction error and inference time of the trained dynamics models.

    python -m experiments.eval_prediction --preset paper|quick|test [--workdir DIR]
        [--dataset PATH]

Reads the models that ``experiments.train_dynamics`` left under ``DIR/<model>/`` and the
same dataset; writes ``DIR/dynamics.json``, ``dynamics_rmse.png`` (the paper's Fig. 6) and
``dynamics_time.png`` (Fig. 7) (:func:`dlom_jax.train.dynamics.evaluate_prediction`).
"""

from __future__ import annotations

from pathlib import Path

from dlom_jax import cli
from dlom_jax.train.dynamics import evaluate_prediction
from dlom_jax.utils import enable_compilation_cache


def main(argv=None) -> None:
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=cli.dataset_flags)
  enable_compilation_cache()
  workdir = Path(args.workdir or f"runs/dynamics_{cfg.name}")
  results = evaluate_prediction(cfg, workdir, args.dataset, progress=not args.no_progress)
  for name, r in results["models"].items():
    print(f"{name}: RMSE step 1 {r['rmse_mm'][0]:.2f} mm, step {len(r['rmse_mm'])} "
          f"{r['rmse_mm'][-1]:.2f} mm; {r['inference_ms']['1']:.3f} ms at batch 1")
  print(f"wrote {workdir / 'dynamics.json'}")


if __name__ == "__main__":
  main()
