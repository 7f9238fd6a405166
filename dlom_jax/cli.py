"""Shared command line for every ``python -m experiments.<name>`` module."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing
from typing import Callable
from pathlib import Path

from dlom_jax import config as config_lib
from dlom_jax.utils import atomic_write_text, read_json


def parse(description: str, argv: list[str] | None = None, default_preset: str = "paper",
          default_workdir: str | None = None,
          add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
          subcommand: str | None = None, usage: str | None = None,
          ) -> tuple[config_lib.Config, argparse.Namespace]:
  """Parses ``--preset``, ``--workdir`` and ``--section.field=value`` overrides.

  ``add_arguments`` adds an experiment's own flags; ``subcommand`` names the form of a
  command that has several (``plan_headroom extract``), for its usage line, and ``usage``
  replaces the generated one. Returns the validated config and the parsed flags.
  """
  parser = argparse.ArgumentParser(
      prog=_experiment_prog(),
      usage=usage,
      description=description,
      # The experiments' docstrings are the help text: keep their usage lines as written.
      formatter_class=argparse.RawDescriptionHelpFormatter,
      epilog="Any config field can be overridden, e.g. --sim.n_capsules=10 --sim.timestep=0.001.")
  if subcommand is not None:
    parser.prog += f" {subcommand}"
  parser.add_argument("--preset", default=default_preset, choices=sorted(config_lib.PRESETS))
  parser.add_argument("--workdir", default=default_workdir,
                      help="where outputs go (default depends on the experiment)")
  if add_arguments is not None:
    add_arguments(parser)
  args, rest = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
  hints = typing.get_type_hints(config_lib.Config)
  top = {name for name, hint in hints.items() if not dataclasses.is_dataclass(hint)}
  for arg in rest:
    key = arg[2:].partition("=")[0] if arg.startswith("--") else None
    if key is not None and "." not in key and key not in top:
      # Not an override (those name a section's field): a mistyped flag of this command.
      flags = sorted(o for a in parser._actions for o in a.option_strings if o != "-h")
      parser.error(f"unrecognized flag {arg!r}; this command's flags are {', '.join(flags)}, "
                   "and config overrides look like --section.field=value")
  try:
    cfg = config_lib.apply_overrides(config_lib.get_preset(args.preset), rest).validate()
  except config_lib.ConfigError as e:
    parser.error(str(e))
  return cfg, args


def _experiment_prog() -> str | None:
  """``python -m experiments.<name>`` for an experiment run with ``-m``; else None, and
  argparse names the script itself."""
  spec = getattr(sys.modules.get("__main__"), "__spec__", None)
  if spec is not None and (spec.name or "").startswith("experiments."):
    return f"python -m {spec.name}"
  return None


def read_results(flag: str, path: str | Path, is_kind: Callable[[object], bool],
                 kind: str) -> dict:
  """A results file named by a command's ``flag``, or an exit that names the flag, the
  file and what is wrong: unreadable, not JSON, or not ``kind`` (``is_kind`` is False)."""
  try:
    return read_json(path, is_kind, kind)
  except ValueError as e:
    raise SystemExit(f"{flag} {e}") from None


def write_config(cfg: config_lib.Config, workdir: str | Path, name: str = "config.json") -> Path:
  """Writes the resolved config next to the results, as ``name``: an experiment that adds
  its results to another's work directory names its own, leaving that one's config."""
  path = Path(workdir) / name
  atomic_write_text(path, config_lib.to_json(cfg) + "\n")
  return path


def dataset_flags(parser: argparse.ArgumentParser) -> None:
  """``--dataset PATH`` and ``--no-progress``, shared by the experiments that read data."""
  parser.add_argument("--dataset", default=None, help="dataset directory (default WORKDIR/dataset)")
  parser.add_argument("--no-progress", action="store_true", help="hide progress bars")


def model_flags(parser: argparse.ArgumentParser, static: bool = True) -> None:
  """``--transformers DIR`` and ``--dynamics DIR`` (and ``--static-transformers DIR``)."""
  parser.add_argument("--transformers", default=None,
                      help="directory with p2ft/ and f2pt/ (the planner's moving-data models)")
  parser.add_argument("--dynamics", default=None, help="directory with ea_pe_gat/")
  if static:
    parser.add_argument("--static-transformers", default=None,
                        help="directory with the equilibrium-trained p2ft/ and f2pt/ "
                        "(the hybrid_static strategy's planner)")


def tasks_flag(parser: argparse.ArgumentParser) -> None:
  """``--tasks FILE``: a saved task suite; left out, the suites are drawn into WORKDIR."""
  parser.add_argument("--tasks", default=None,
                      help="task file (default WORKDIR/tasks.npz, drawn and saved there if "
                      "missing); a named file must exist")


def require_tasks(args: argparse.Namespace) -> None:
  """Refuses a run of the committed suites' studies without ``--tasks`` (they draw none)."""
  if args.tasks is None:
    raise SystemExit("--tasks: name the task file (e.g. results/tasks_paper.npz)")
