"""Where users wait: the closed loop's control step for one task and for Table I's Hybrid
batch, the MPC programs' compile and the dataset's cold collection, before and after.

    python -m experiments.bench_perf --preset paper --tasks results/tasks_paper.npz
        [--workdir results] [--demo-before STAGES_JSON] [--demo-after STAGES_JSON]
        [--control.unroll=10] ...

Writes ``DIR/perf.json`` (``before``, ``after``, ``runs``, ``definitions``) and
``DIR/perf.md`` (:func:`dlom_jax.control.perf.perf`). Run it alone on the device: its
figures are wall times. It enables no persistent compile cache, so compiles are cold.

    python -m experiments.bench_perf --summarise DIR/perf.json [--demo-before ...]
        [--demo-after ...]

fills in the figures of a run that a time limit cut off, from the measurements its
perf.json kept (:func:`dlom_jax.control.perf.summarise`; the missing ones are None), and
rewrites it and ``perf.md`` beside it, running nothing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dlom_jax import cli
from dlom_jax.control.benchmark import load_study_inputs
from dlom_jax.control.perf import demo_seconds, perf, summarise_file
from dlom_jax.utils import mjx_xla_flags


def _flags(parser: argparse.ArgumentParser) -> None:
  cli.model_flags(parser, static=False)
  cli.tasks_flag(parser)
  parser.add_argument("--summarise", default=None, metavar="PERF_JSON",
                      help="fill in the figures of this cut-off run's perf.json, run nothing")
  for when in ("before", "after"):
    parser.add_argument(f"--demo-{when}", default=None,
                        help=f"stage record (stages.json) of a make demo run {when} the change")


def main(argv=None) -> None:
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=_flags)
  # Read first: a bad record would otherwise surface only after every measurement.
  for flag, record in (("--demo-before", args.demo_before), ("--demo-after", args.demo_after)):
    if record is not None:
      try:
        demo_seconds(record)
      except (OSError, ValueError) as e:
        raise SystemExit(f"{flag} {record}: not a readable stage record ({e})") from None
  if args.summarise:
    _summarise(Path(args.summarise), args.demo_before, args.demo_after)
    return
  cli.require_tasks(args)
  import jax
  if jax.config.jax_compilation_cache_dir:
    raise SystemExit(f"a persistent compile cache is on ({jax.config.jax_compilation_cache_dir}"
                     "): the bench times cold compiles; unset JAX_COMPILATION_CACHE_DIR")
  mjx_xla_flags()
  workdir = Path(args.workdir or f"runs/bench_perf_{cfg.name}")
  cli.write_config(cfg, workdir)
  models, suites, _ = load_study_inputs(cfg, args.tasks, cfg.control.suites, large_only=False,
                                        needs_static=False, transformers_dir=args.transformers,
                                        dynamics_dir=args.dynamics)
  out = perf(cfg, models, suites, workdir, args.demo_before, args.demo_after)
  for form in ("before", "after"):
    print(form, {k: v for k, v in out[form].items() if k != "device"})
  print(f"wrote {workdir / 'perf.json'} and {workdir / 'perf.md'}")


def _summarise(path: Path, demo_before: str | None, demo_after: str | None) -> None:
  out = cli.read_results(
      "--summarise", path, lambda r: isinstance(r, dict) and isinstance(r.get("runs"), dict)
      and "forms" in r, "a perf.json: it holds no 'runs' and 'forms'")
  summarise_file(out, path, demo_before, demo_after)
  for form in ("before", "after"):
    print(form, {k: v for k, v in out[form].items() if k != "device"})
  print(f"not measured: {out['not_measured']}")
  print(f"wrote {path} and {path.with_name('perf.md')}")


if __name__ == "__main__":
  main()
