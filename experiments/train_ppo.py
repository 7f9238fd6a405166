"""The RL baseline: trains PPO (brax) on the MJX task and evaluates it on the task suites.

    python -m experiments.train_ppo --preset paper|quick|test [--workdir DIR] [--tasks FILE]
        [--eval-only | --policy RUN] [--ppo.num_timesteps=...]

``--policy pretrained/ppo`` evaluates the committed paper-preset policy without training.

Writes ``DIR/ppo/`` (checkpoints), ``DIR/ppo.json`` and ``DIR/ppo_curve.png``, and adds
the RL row to ``DIR/shape_control.json`` if it exists
(:func:`dlom_jax.rl.evaluate.train_and_evaluate`). A run cut off part way goes on from
its newest checkpoint. Needs the ``rl`` extra (brax).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dlom_jax import cli
from dlom_jax.utils import enable_compilation_cache, mjx_xla_flags


def _flags(parser: argparse.ArgumentParser) -> None:
  cli.tasks_flag(parser)
  parser.add_argument("--eval-only", action="store_true",
                      help="evaluate the newest checkpoint without training")
  parser.add_argument("--policy", default=None, metavar="RUN",
                      help="evaluate this PPO run's newest checkpoint (RUN/checkpoints/, e.g. "
                           "pretrained/ppo) without training; RUN is only read")


def main(argv=None) -> None:
  cfg, args = cli.parse(__doc__, argv, default_preset="paper", add_arguments=_flags)
  mjx_xla_flags()
  enable_compilation_cache()
  from dlom_jax.rl.evaluate import train_and_evaluate  # imports brax

  workdir = Path(args.workdir or f"runs/shape_control_{cfg.name}")
  results = train_and_evaluate(cfg, workdir, args.tasks,
                               train=not (args.eval_only or args.policy), policy_dir=args.policy)
  print(f"RL: ours {results['table']['rl']['ours']}, paper {results['table']['rl']['paper']}")
  sps = results["training"].get("env_steps_per_s")
  if sps:
    print(f"{sps:.0f} env steps/s")
  print(f"wrote {workdir / 'ppo.json'}")


if __name__ == "__main__":
  main()
