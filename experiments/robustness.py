"""Robustness curves: the strategies under sensing noise, occlusion and a rod unlike the
training rod, with a soak count of every episode that went wrong.

    python -m experiments.robustness --preset paper --tasks results/tasks_paper.npz \\
        --static-transformers pretrained/static [--workdir DIR]
        [--control.robustness.levels=none,keypoint_noise_mm=5,occluded_keypoints=3/force] ...

Runs every strategy of ``control.robustness.strategies`` under every level of
``control.robustness.levels`` in one program on the MJX simulator and writes
``DIR/robustness.json`` (``curves``, ``soak``) and ``DIR/robustness.png``
(:func:`dlom_jax.control.robustness.robustness_curves`). A run stopped by a time limit
resumes where it stopped.

    python -m experiments.robustness --replot DIR/robustness.json

redraws ``DIR/robustness.png`` from a finished run's results, running nothing.

    python -m experiments.robustness --merge RUN_A/robustness.json RUN_B/robustness.json \
        --workdir DIR

writes ``DIR/robustness.json`` and ``.png`` from runs of the same levels and tasks with
other strategies, e.g. the MPC strategies and, in another call, the PPO policy
(:func:`dlom_jax.control.robustness.merge_runs`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dlom_jax import cli
from dlom_jax.control.robustness import is_results, merge_runs, plot_curves, robustness_curves
from dlom_jax.utils import enable_compilation_cache, mjx_xla_flags, write_json


def _flags(parser: argparse.ArgumentParser) -> None:
  cli.model_flags(parser)
  cli.tasks_flag(parser)
  parser.add_argument("--replot", default=None, metavar="ROBUSTNESS_JSON",
                      help="redraw the figure beside this results file and run nothing")
  parser.add_argument("--merge", nargs="+", default=None, metavar="ROBUSTNESS_JSON",
                      help="merge these runs' results into WORKDIR/robustness.json and run "
                           "nothing")


def main(argv=None) -> None:
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=_flags)
  if args.replot:
    path = Path(args.replot)
    results = cli.read_results("--replot", path, is_results,
                               "a robustness.json: it holds no 'curves' and 'suites'")
    plot_curves(results, path.with_suffix(".png"))
    print(f"wrote {path.with_suffix('.png')}")
    return
  if args.merge:
    if not args.workdir:
      raise SystemExit("--merge: name the --workdir the merged robustness.json goes to")
    out = Path(args.workdir)
    if any(Path(p).resolve() == (out / "robustness.json").resolve() for p in args.merge):
      raise SystemExit(f"--workdir {args.workdir}: the merged robustness.json would overwrite "
                       "one of its --merge parts; merge into another directory")
    parts = [cli.read_results("--merge", Path(p), is_results,
                              "a robustness.json: it holds no 'curves' and 'suites'")
             for p in args.merge]
    try:
      merged = merge_runs(parts)
    except ValueError as e:
      raise SystemExit(f"--merge: {e}") from None
    write_json(out / "robustness.json", merged)
    plot_curves(merged, out / "robustness.png")
    print(f"wrote {out / 'robustness.json'}: {len(merged['curves'])} curves")
    return
  cli.require_tasks(args)
  mjx_xla_flags()
  enable_compilation_cache()
  workdir = Path(args.workdir or f"runs/robustness_{cfg.name}")
  out = robustness_curves(cfg, workdir, args.tasks, args.transformers, args.dynamics,
                          args.static_transformers)
  suite = next(iter(out["suites"]))
  for c in out["curves"]:
    large = c[suite].get("large")
    if large:
      print(f"{c['strategy']} {c['label']}: {suite} large {large['success_rate']:.1%} "
            f"(held {large['held_success_rate']:.1%})")
  soak = out["soak"]
  print(f"soak: {soak['unstable']} unstable, {soak['non_finite']} non-finite of "
        f"{soak['episodes']} episodes")
  print(f"wrote {workdir / 'robustness.json'}")


if __name__ == "__main__":
  main()
