"""The RL baseline's experiment: PPO (brax) trained on the MJX task, evaluated on the suites.

Training tasks come from a pool of their own (``ppo.task_seed``); :func:`evaluate_policy`
runs the deterministic policy on the ``paper`` and ``extended`` suites of the shape-control
benchmark through the same episode outputs and metrics as the MPC strategies.
:func:`train_and_evaluate` writes ``WORKDIR/ppo/`` (brax checkpoints, ``metrics.jsonl``),
``WORKDIR/ppo.json`` (training curve, throughput, the RL row of Table I beside the paper's,
the extended suite with 95% intervals) and ``WORKDIR/ppo_curve.png``; if
``WORKDIR/shape_control.json`` exists, its table gains the RL row (and the benchmark adds
it from ``ppo.json`` when that runs later). Needs the ``rl`` extra (brax).
``python -m experiments.train_ppo`` is its command line.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax import cli, config as config_lib
from dlom_jax.control import metrics, tasks as tasks_lib
from dlom_jax.control.benchmark import (PAPER_TABLE, SHAPE_CONTROL_KIND, is_shape_control,
                                        merge_rl_row)
from dlom_jax.control.strategies import policy_inputs, run_policy_episode, to_numpy
from dlom_jax.sim import DLOEnv
from dlom_jax.utils import display_path, provenance, read_json, save_figure, write_json


def evaluate_policy(cfg: config_lib.Config, sim: DLOEnv, policy, suites: dict) -> dict:
  """Per-suite summaries (and per-task rows for the paper suite) of a policy.

  Every suite's episodes run as one vmapped program (one compile of the 40-capsule
  simulator, not one per suite size).
  """
  run = jax.jit(jax.vmap(lambda s, t: run_policy_episode(
      sim, policy, s, t, cfg.control.n_steps, **policy_inputs(cfg.ppo))))
  joined = tasks_lib.join_suites(suites)
  every = to_numpy(run(joined.start_states(sim), jnp.asarray(joined.target_keypoints)))
  results = {}
  for name, sl in tasks_lib.suite_slices(suites).items():
    suite = suites[name]
    out = {k: v[sl] for k, v in every.items()}
    m = metrics.episode_metrics(out["rmse"], out["keypoints"], out["actions"],
                                suite.start_keypoints, cfg.sim, cfg.control, out["unstable"],
                                wrench=out["wrench"])
    entry = metrics.summarise(m, suite.large)
    entry["unstable_episodes"] = int(out["unstable"].sum())
    if name == "paper":
      entry["tasks"] = [{"large": bool(suite.large[b]),
                         "final_rmse_mm": float(m["final_rmse_mm"][b]),
                         "success": bool(m["success"][b])} for b in range(len(suite))]
      entry["rmse_curves_mm"] = (1e3 * out["rmse"]).round(2).tolist()
    results[name] = entry
  return results


def plot_curve(curve: list[dict], path: Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  steps = [r["env_steps"] for r in curve]
  fig, ax = plt.subplots(figsize=(5, 3.2))
  ax.plot(steps, [r.get("eval/episode_reward", np.nan) for r in curve], "o-")
  ax.set(xlabel="environment steps", ylabel="eval episode reward (−Σ RMSE, m)",
         title="PPO training curve")
  fig.tight_layout()
  save_figure(fig, path)


def train_and_evaluate(cfg: config_lib.Config, workdir: str | Path, tasks_path=None,
                       train: bool = True, policy_dir: str | Path | None = None) -> dict:
  """Trains PPO under ``workdir/ppo`` (going on from a cut-off run's newest checkpoint),
  or with ``train`` false only evaluates it, on the task suites; writes
  ``workdir/ppo.json`` (and the RL row into ``workdir/shape_control.json`` if there).
  ``policy_dir``: evaluate that PPO run instead (its ``checkpoints/``, e.g.
  ``pretrained/ppo``), without training; it is read, never written."""
  from dlom_jax.rl import ppo

  workdir = Path(workdir)
  if policy_dir is not None and train:
    raise ValueError(f"policy_dir={policy_dir!s}: a committed policy is evaluated, not trained "
                     "on; pass train=False")
  run = Path(policy_dir) if policy_dir is not None else workdir / "ppo"
  # What the user named, and the table the row goes into, are checked before any work.
  if policy_dir is not None and ppo.latest_checkpoint(run) is None:
    raise FileNotFoundError(f"--policy {run}: no PPO checkpoint under {run / 'checkpoints'}")
  table = workdir / "shape_control.json"
  if table.exists():
    preset = read_json(table, is_shape_control, SHAPE_CONTROL_KIND).get("preset")
    if preset != cfg.name:
      raise ValueError(f"{table} holds the {preset!r} preset's Table I, and this run is "
                       f"{cfg.name!r}'s: its RL row would go into another preset's table; "
                       "use another --workdir")
  sim = DLOEnv(cfg.sim)
  suites = tasks_lib.named_or_drawn_suites(sim, cfg, tasks_path, workdir / "tasks.npz")
  # Beside ppo.json: the directory's config.json describes its shape_control.json.
  cli.write_config(cfg, workdir, "ppo_config.json")
  if train:  # goes on from an earlier, cut-off run's newest checkpoint
    summary = ppo.train(cfg, run, ppo.make_env(cfg, sim), log=lambda m: print(m, flush=True))
  else:  # evaluating only: the training an earlier run reported
    summary = ppo.training_summary(run)
  if summary.get("curve"):
    plot_curve(summary["curve"], workdir / "ppo_curve.png")
  policy = ppo.load_policy(run, cfg)
  evaluation = evaluate_policy(cfg, sim, policy, suites)
  paper = evaluation.get("paper", {})
  row = {"ours": {"large": paper.get("large", {}).get("success_rate"),
                  "small": paper.get("small", {}).get("success_rate"),
                  "rmse_mm": paper.get("all", {}).get("final_rmse_mm_mean")},
         "paper": PAPER_TABLE["rl"]}
  results = {"provenance": provenance(), "preset": cfg.name, "training": summary,
             "checkpoint": display_path(ppo.latest_checkpoint(run)),
             "table": {"rl": row},
             "suites": evaluation}
  write_json(workdir / "ppo.json", results)
  if table.exists():
    write_json(table, merge_rl_row(read_json(table, is_shape_control, SHAPE_CONTROL_KIND),
                                   results))
  return results
