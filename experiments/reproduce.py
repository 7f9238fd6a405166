"""The whole pipeline, stage by stage, resumable, with a generated report.

    python -m experiments.reproduce --preset paper|quick|test [--workdir DIR]
        [--stages collect,dynamics,...] [--jobs N] [any --section.field=value]
    python -m experiments.reproduce --preset paper --workdir results --stages report

Stages, in order: collect, dynamics, transformers, equilibria, statics, prediction,
tasks, shape_control, sweep, ppo and report (:mod:`dlom_jax.pipeline`). Each writes under DIR and is
recorded in ``DIR/stages.json`` once done; after a failure or a time limit the same command resumes.
``DIR/REPORT.md`` sets every result beside the paper's. The second form draws the report
alone over a folder that holds the result files of separate runs side by side, such as
``results/``.
"""

from __future__ import annotations

import argparse
import sys
import traceback
from pathlib import Path

from dlom_jax import cli
from dlom_jax.pipeline import STAGES, StageError, reproduce
from dlom_jax.report import report
from dlom_jax.utils import atomic_write_text, enable_compilation_cache, mjx_xla_flags


def _flags(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--stages", default=",".join(STAGES),
                      help=f"comma-separated subset of {','.join(STAGES)}")
  parser.add_argument("--no-progress", action="store_true")
  parser.add_argument("--jobs", type=int, default=1,
                      help="stages run at once, each in its own process as soon as the ones "
                      "it reads are done (2 on a 2-core CPU: compiles use one core each)")


def main(argv=None) -> None:
  mjx_xla_flags()
  cfg, args = cli.parse(__doc__, argv, default_preset="quick", add_arguments=_flags)
  enable_compilation_cache()
  stages = tuple(s for s in args.stages.split(",") if s)
  if not stages:
    raise SystemExit(f"--stages={args.stages!r} names no stage; choose from {','.join(STAGES)}")
  unknown = [s for s in stages if s not in STAGES]
  if unknown:
    raise SystemExit(f"--stages: unknown {unknown}; choose from {','.join(STAGES)}")
  workdir = Path(args.workdir or f"runs/reproduce_{cfg.name}")
  if stages == ("report",) and not workdir.is_dir():
    raise SystemExit(f"--workdir {workdir}: no such directory of results to report on")
  if stages == ("report",) and not (workdir / "stages.json").exists():
    # A folder of results from separate runs (such as results/): only the report is drawn,
    # and no stage record or config is written there.
    atomic_write_text(workdir / "REPORT.md", report(cfg, workdir))
    print(f"wrote {workdir / 'REPORT.md'}")
    return
  try:
    reproduce(cfg, workdir, stages, progress=not args.no_progress, jobs=args.jobs)
  except StageError as e:
    traceback.print_exception(e.__cause__)
    print(f"error: {e}", file=sys.stderr)
    raise SystemExit(1) from None
  print(f"wrote {workdir / 'REPORT.md'}" if "report" in stages else "done")


if __name__ == "__main__":
  main()
