"""PPO on the shape-control environment, with brax's trainer (``brax.training.agents.ppo``).

:func:`train` builds the environment from a held-out task pool and runs brax's PPO
with the paper's networks (actor and critic each an MLP of three hidden layers of
512). brax saves the policy (observation normaliser, actor and critic) with orbax
under ``WORKDIR/checkpoints/<env steps>/`` at every evaluation; a new run in the same
directory starts from the newest parameters (brax restores parameters only, not the
optimizer state). :func:`load_policy` rebuilds the deterministic policy from there.
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax.config import Config
from dlom_jax.control.tasks import draw_equilibria, feasible
from dlom_jax.rl.env import ShapeControlEnv, observation_size
from dlom_jax.sim import DLOEnv
from dlom_jax.utils import atomic_write_text


def make_env(cfg: Config, sim: DLOEnv | None = None) -> ShapeControlEnv:
  """The training environment: its own pool of equilibria (seed ``ppo.task_seed``), paired
  as the task suites are (within ``control.tasks.max_travel_steps``)."""
  sim = sim or DLOEnv(cfg.sim)
  pool = draw_equilibria(sim, cfg, cfg.ppo.task_seed, cfg.ppo.task_pool)
  pose = np.asarray(pool["ee_pose"])[np.asarray(pool["ok"], bool)]
  fits = feasible(pose[:, None], pose[None], cfg) & ~np.eye(len(pose), dtype=bool)
  if not fits.any():
    raise ValueError(f"no pair of the PPO task pool (ppo.task_pool={cfg.ppo.task_pool}) fits "
                     f"control.tasks.max_travel_steps={cfg.control.tasks.max_travel_steps}")
  return ShapeControlEnv(sim, pool, include_wrench=cfg.ppo.include_wrench,
                         success_tol=cfg.control.success_tol, pairs=np.argwhere(fits))


def latest_checkpoint(workdir: str | Path) -> Path | None:
  ckpts = sorted((Path(workdir) / "checkpoints").glob("[0-9]" * 12))
  return ckpts[-1] if ckpts else None


def train(cfg: Config, workdir: str | Path, env: ShapeControlEnv | None = None,
          log: Callable[[str], None] | None = None) -> dict:
  """Trains PPO; returns a summary with the training curve and throughput.

  Writes ``WORKDIR/metrics.jsonl`` (one line per evaluation), the brax checkpoints and,
  once done, the summary as ``WORKDIR/summary.json``.
  """
  from brax.training.agents.ppo import train as ppo_train

  pc = cfg.ppo
  workdir = Path(workdir).absolute()
  workdir.mkdir(parents=True, exist_ok=True)
  env = env or make_env(cfg)
  factory = network_factory(cfg)
  curve: list[dict] = []
  t0 = time.perf_counter()

  def progress(step: int, metrics: dict) -> None:
    row = {"env_steps": int(step), "wall_s": time.perf_counter() - t0,
           **{k: float(v) for k, v in metrics.items() if np.ndim(v) == 0}}
    curve.append(row)
    atomic_write_text(workdir / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in curve))
    if log:
      log(f"PPO {step} env steps: eval reward {row.get('eval/episode_reward', float('nan')):.3f}")

  restore = latest_checkpoint(workdir)
  _, params, _ = ppo_train.train(
      environment=env, num_timesteps=pc.num_timesteps, episode_length=pc.episode_length,
      num_envs=pc.num_envs, unroll_length=pc.unroll_length, batch_size=pc.batch_size,
      num_minibatches=pc.num_minibatches, num_updates_per_batch=pc.num_updates_per_batch,
      learning_rate=pc.learning_rate, entropy_cost=pc.entropy_cost, discounting=pc.discounting,
      reward_scaling=pc.reward_scaling, max_grad_norm=pc.max_grad_norm or None,
      normalize_observations=True, network_factory=factory,
      num_evals=pc.num_evals, num_eval_envs=pc.num_eval_envs, seed=pc.seed,
      progress_fn=progress, save_checkpoint_path=str(workdir / "checkpoints"),
      restore_checkpoint_path=str(restore) if restore else None)
  train_s = time.perf_counter() - t0
  # Throughput between the first and the last evaluation: compile and the first
  # evaluation's episodes are outside it.
  steps = [r["env_steps"] for r in curve]
  walls = [r["wall_s"] for r in curve]
  sps = ((steps[-1] - steps[0]) / (walls[-1] - walls[0])
         if len(curve) > 1 and walls[-1] > walls[0] else None)
  n_params = int(sum(np.size(p) for p in jax.tree_util.tree_leaves(params[1])))
  summary = {"train_s": train_s, "env_steps": steps[-1] if steps else 0,
             "env_steps_per_s": sps, "sps_note": "env steps between the first and last "
             "evaluation over the wall time between them (evaluation episodes included)",
             "restored_from": str(restore) if restore else None, "actor_params": n_params,
             "curve": curve}
  # Kept beside the checkpoints, so an evaluation-only run still reports the training.
  atomic_write_text(workdir / "summary.json", json.dumps(summary, indent=1) + "\n")
  return summary


def training_summary(workdir: str | Path) -> dict:
  """What the last finished :func:`train` in ``workdir`` returned ({} if none finished)."""
  path = Path(workdir) / "summary.json"
  return json.loads(path.read_text()) if path.exists() else {}


def network_factory(cfg: Config):
  """brax's PPO network factory with the sizes of ``cfg.ppo`` (trainer and loader share it)."""
  from brax.training.agents.ppo import networks as ppo_networks

  return functools.partial(ppo_networks.make_ppo_networks,
                           policy_hidden_layer_sizes=cfg.ppo.hidden,
                           value_hidden_layer_sizes=cfg.ppo.hidden)


def load_policy(workdir: str | Path, cfg: Config) -> Callable[[jax.Array], jax.Array]:
  """The newest checkpoint's deterministic policy, ``observation -> u`` in physical units.

  (brax's own ``checkpoint.load_policy`` cannot read back the initialiser names it
  writes in this release, so the networks are rebuilt from the config instead.)
  """
  from brax.training import checkpoint
  from brax.training.acme import running_statistics
  from brax.training.agents.ppo import networks as ppo_networks

  path = latest_checkpoint(workdir)
  if path is None:
    raise FileNotFoundError(f"{workdir}: no PPO checkpoint under checkpoints/")
  params = checkpoint.load(path.absolute())
  nets = network_factory(cfg)(observation_size(cfg.sim.n_keypoints, cfg.ppo.include_wrench), 3,
                              preprocess_observations_fn=running_statistics.normalize)
  make_policy = ppo_networks.make_inference_fn(nets)
  inference = make_policy((params[0], params[1]), deterministic=True)
  u_max = jnp.asarray(cfg.sim.u_max, jnp.float32)

  def policy(obs: jax.Array) -> jax.Array:
    action, _ = inference(obs, jax.random.PRNGKey(0))
    return jnp.clip(action, -1.0, 1.0) * u_max

  return policy
