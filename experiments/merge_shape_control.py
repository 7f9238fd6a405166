"""Merges shape-control runs of the same tasks with different strategies into one table.

    python -m experiments.merge_shape_control --workdir DIR RUN_A/shape_control.json \\
        RUN_B/shape_control.json [--rl results/ppo.json]

A benchmark too long for one call runs its programs separately (one per horizon, say,
with ``--control.strategies`` split between them); this writes ``DIR/shape_control.json``
with their union, each part's provenance and timing kept
(:func:`dlom_jax.control.benchmark.merge_results`), and copies the parts' figures to
``DIR/part<i>/`` (a part that lies in ``DIR/<folder>/`` keeps its figures there).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from dlom_jax import cli
from dlom_jax.control.benchmark import (PPO_RESULTS_KIND, SHAPE_CONTROL_KIND, is_ppo_results,
                                        is_shape_control, merge_results)
from dlom_jax.utils import write_json


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(prog="python -m experiments.merge_shape_control",
                                   description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("parts", nargs="+", help="shape_control.json files to merge, in order")
  parser.add_argument("--workdir", required=True, help="where the merged table goes")
  parser.add_argument("--rl", default=None, help="a ppo.json whose RL row joins the table")
  args = parser.parse_args(argv)
  paths = [Path(p) for p in args.parts]
  target = (Path(args.workdir) / "shape_control.json").resolve()
  if any(p.resolve() == target for p in paths):
    raise SystemExit(f"--workdir {args.workdir}: the merged table would overwrite its part "
                     f"{target}; merge into another directory")
  parts = [cli.read_results("part", p, is_shape_control, SHAPE_CONTROL_KIND) for p in paths]
  rl = (cli.read_results("--rl", args.rl, is_ppo_results, PPO_RESULTS_KIND)
        if args.rl else None)
  merged = merge_results(parts, rl)
  out = Path(args.workdir)
  # Each part's figures, in the parts' order: in place when the part lies in DIR already,
  # copied to DIR/part<i>/ otherwise.
  merged["part_dirs"] = []
  for i, p in enumerate(paths):
    inside = p.parent.resolve().parent == out.resolve()
    folder = p.parent.name if inside else f"part{i}"
    merged["part_dirs"].append(folder)
    if not inside:
      for fig in p.parent.glob("shape_control_*.png"):
        (out / folder).mkdir(parents=True, exist_ok=True)
        shutil.copy(fig, out / folder / fig.name)
  write_json(out / "shape_control.json", merged)
  print(f"wrote {out / 'shape_control.json'}: {', '.join(merged['table'])}")


if __name__ == "__main__":
  main()
