"""PPO on the shape-control environment, with brax's trainer (``brax.training.agents.ppo``).

:func:`train` builds the environment from a held-out task pool and runs brax's PPO
with the paper's networks (actor and critic each an MLP of three hidden layers of
512). The policy (observation normaliser, actor and critic) is saved with brax's orbax
checkpointing under ``WORKDIR/checkpoints/<env steps>/`` at every evaluation; a run cut
off part way goes on from the newest one when started again. :func:`load_policy`
rebuilds the deterministic policy from there.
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
from dlom_jax.control.strategies import policy_inputs
from dlom_jax.control.tasks import draw_equilibria, feasible
from dlom_jax.rl import brax_compat
from dlom_jax.rl.env import ShapeControlEnv, observation_size
from dlom_jax.sim import DLOEnv
from dlom_jax.utils import atomic_write_text, display_path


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
  return ShapeControlEnv(sim, pool, **policy_inputs(cfg.ppo),
                         success_tol=cfg.control.success_tol, pairs=np.argwhere(fits))


# The SHA-256 of each checkpoint's files (dlom_jax.train.trainer.checkpoint_digest), kept
# beside them: orbax stores raw arrays with no checksum, so a flipped byte would otherwise
# load as a wrong weight without a word. A directory without the record (from before it)
# is read unchecked.
CHECKPOINT_DIGESTS = "sha256.json"


def _digest_record(root: Path) -> dict | None:
  """{checkpoint name: SHA-256} of ``root`` (``WORKDIR/checkpoints``); None without one."""
  from dlom_jax.utils import read_json

  record = root / CHECKPOINT_DIGESTS
  if not record.exists():
    return None
  return read_json(record, lambda r: isinstance(r, dict), "a checkpoint digest record")


def latest_checkpoint(workdir: str | Path) -> Path | None:
  """The newest checkpoint under ``WORKDIR/checkpoints/``, named by its environment steps.

  Where the digest record exists, the newest one it records (as dlom_jax.train.trainer
  resumes from its newest recorded step): a newer one was saved by a run that stopped
  before recording it, and is ignored (overwritten if a later leg saves the same step).
  """
  root = Path(workdir) / "checkpoints"
  ckpts = sorted(root.glob("[0-9]" * 12))
  steps = _digest_record(root) if ckpts else None
  if steps is not None:
    kept = [p for p in ckpts if p.name in steps]
    if not kept and steps:
      raise ValueError(f"{root}: none of the checkpoints {[p.name for p in ckpts]} is in "
                       f"{root / CHECKPOINT_DIGESTS} (which records {sorted(steps)}); the "
                       "files were mixed")
    ckpts = kept
  return ckpts[-1] if ckpts else None


def record_checkpoint(path: Path) -> None:
  """Adds the digest of the checkpoint at ``path`` (``checkpoints/<steps>``) to the record."""
  from dlom_jax.train.trainer import checkpoint_digest

  steps = _digest_record(path.parent) or {}
  steps[path.name] = checkpoint_digest(path)
  atomic_write_text(path.parent / CHECKPOINT_DIGESTS,
                    json.dumps(dict(sorted(steps.items())), indent=1) + "\n")


def check_checkpoint_files(path: Path) -> None:
  """Refuses the checkpoint at ``path`` if its files differ from those recorded when it was
  saved, or if the record exists and lacks it (a run stopped before recording it)."""
  from dlom_jax.train.trainer import checkpoint_digest

  steps = _digest_record(path.parent)
  if steps is None:
    return
  if path.name not in steps:
    raise ValueError(f"{path}: not in {path.parent / CHECKPOINT_DIGESTS} (which records "
                     f"{sorted(steps)}); the run stopped before recording it, and resuming "
                     "ignores it")
  got = checkpoint_digest(path)
  if got != steps[path.name]:
    raise ValueError(f"{path}: its files have changed since training saved them (SHA-256 "
                     f"{got[:12]}..., recorded {str(steps[path.name])[:12]}...); it is corrupt")


def _read_curve(workdir: Path) -> list[dict]:
  path = workdir / "metrics.jsonl"
  return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def train(cfg: Config, workdir: str | Path, env: ShapeControlEnv | None = None,
          log: Callable[[str], None] | None = None) -> dict:
  """Trains PPO to ``ppo.num_timesteps`` environment steps in all; returns a summary with
  the training curve and throughput.

  Writes ``WORKDIR/metrics.jsonl`` (one line per evaluation), a checkpoint per
  evaluation under ``WORKDIR/checkpoints/<env steps in all>/`` and, once done, the
  summary as ``WORKDIR/summary.json``. A run cut off part way goes on when called again
  in the same directory: it starts from the newest checkpoint and trains only the steps
  still to do, as one more leg. brax restores the observation normaliser, actor and
  critic, not the optimizer state, so each leg starts Adam afresh.
  """
  from brax.training.agents.ppo import checkpoint
  from brax.training.agents.ppo import train as ppo_train

  pc = cfg.ppo
  workdir = Path(workdir).absolute()
  workdir.mkdir(parents=True, exist_ok=True)
  restore = latest_checkpoint(workdir)
  _check_training_record(cfg, workdir, resuming=restore is not None)
  if restore is not None:
    check_checkpoint_files(restore)  # brax would resume from damaged weights unwarned
  elif not (workdir / "checkpoints" / CHECKPOINT_DIGESTS).exists():
    # A new run writes its record before its first checkpoint, so a first checkpoint that a
    # stop leaves unrecorded is ignored, not read unchecked like one from before the record.
    (workdir / "checkpoints").mkdir(exist_ok=True)
    atomic_write_text(workdir / "checkpoints" / CHECKPOINT_DIGESTS, "{}\n")
  done = int(restore.name) if restore else 0
  # Evaluations after the newest checkpoint belong to no saved policy.
  curve = [r for r in _read_curve(workdir) if r["env_steps"] <= done]
  leg = 1 + max((r.get("leg", 1) for r in curve), default=0)
  remaining = pc.num_timesteps - done
  t0 = time.perf_counter()
  params = None
  if remaining > 0:
    # The last finished leg's summary no longer describes the run once this leg starts:
    # cut off, the run reports its curve so far (training_summary).
    (workdir / "summary.json").unlink(missing_ok=True)
    env = env or make_env(cfg)
    factory = network_factory(cfg)
    ckpt_config = checkpoint.network_config(
        observation_size=env.observation_size, action_size=env.action_size,
        normalize_observations=True, network_factory=factory)

    def save(step: int, make_policy, leg_params) -> None:
      # brax names its checkpoints by the leg's own steps; these are named by all steps.
      if step > 0:
        checkpoint.save(workdir / "checkpoints", done + step, leg_params, ckpt_config)
        record_checkpoint(workdir / "checkpoints" / f"{done + step:012d}")  # brax's name

    def progress(step: int, metrics: dict) -> None:
      row = {"env_steps": done + int(step), "leg": leg, "wall_s": time.perf_counter() - t0,
             **{k: float(v) for k, v in metrics.items() if np.ndim(v) == 0}}
      if row["env_steps"] in {r["env_steps"] for r in curve}:
        return  # the restored policy, evaluated at the end of the last leg
      curve.append(row)
      atomic_write_text(workdir / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in curve))
      if log:
        log(f"PPO {row['env_steps']} env steps: eval reward "
            f"{row.get('eval/episode_reward', float('nan')):.3f}")

    num_evals = brax_num_evals(pc.num_evals, remaining, pc.num_timesteps)
    with brax_compat():
      _, params, _ = ppo_train.train(
          environment=env, num_timesteps=remaining, episode_length=pc.episode_length,
          num_envs=pc.num_envs, unroll_length=pc.unroll_length, batch_size=pc.batch_size,
          num_minibatches=pc.num_minibatches, num_updates_per_batch=pc.num_updates_per_batch,
          learning_rate=pc.learning_rate, entropy_cost=pc.entropy_cost,
          discounting=pc.discounting, reward_scaling=pc.reward_scaling,
          max_grad_norm=pc.max_grad_norm or None, normalize_observations=True,
          network_factory=factory, num_evals=num_evals, num_eval_envs=pc.num_eval_envs,
          seed=pc.seed + leg - 1,  # a new leg does not replay the last one's episodes
          progress_fn=progress, policy_params_fn=save,
          restore_checkpoint_path=str(restore) if restore else None)
  summary = _summary(curve, time.perf_counter() - t0, restore, params)
  # Kept beside the checkpoints, so an evaluation-only run still reports the training.
  atomic_write_text(workdir / "summary.json", json.dumps(summary, indent=1) + "\n")
  return summary


TRAINING_RECORD = "train.json"


def _check_training_record(cfg: Config, workdir: Path, resuming: bool) -> None:
  """A leg must train as the legs before it: another learning rate, network, rod or task
  pool would splice two runs into one policy. The total steps and the evaluations' count
  may change (a longer run is more legs). A run from before the record gets it now."""
  from dlom_jax.config import as_saved
  from dlom_jax.utils import run_record_differences

  ppo = {k: v for k, v in as_saved(cfg.ppo).items() if k not in ("num_timesteps", "num_evals")}
  record = {"ppo": ppo, "sim": as_saved(cfg.sim), "data": as_saved(cfg.data),
            "tasks": as_saved(cfg.control.tasks), "success_tol": cfg.control.success_tol}
  diffs = run_record_differences(workdir / TRAINING_RECORD, record, resuming)
  if diffs:
    raise ValueError(f"{workdir} holds a PPO run trained with another config "
                     f"({len(diffs)} difference(s), first: {diffs[0]}); resume it with the "
                     "same one, or use another work directory")


def brax_num_evals(num_evals: int, remaining: int, num_timesteps: int) -> int:
  """brax's ``num_evals`` for a leg with ``remaining`` of ``num_timesteps`` steps to do.

  brax trains ``max(num_evals - 1, 1)`` iterations, evaluating after each and, only when
  ``num_evals`` > 1, once before training. The evaluations keep their spacing: a leg with
  half the steps to do gets half. ``ppo.num_evals`` = 1 asks for one iteration and the
  evaluation after it alone: brax's evaluation compiles twice when it runs both before
  and after training (docs/control.md), and the quick preset saves that compile.
  """
  if num_evals == 1:
    return 1
  return max(2, 1 + round((num_evals - 1) * remaining / num_timesteps))


def _summary(curve: list[dict], train_s: float | None, restore: Path | None, params) -> dict:
  # Throughput between each leg's first and last evaluation: compiles and the first
  # evaluation's episodes are outside it.
  legs = sorted({r.get("leg", 1) for r in curve})
  steps = walls = 0.0
  for leg in legs:
    rows = [r for r in curve if r.get("leg", 1) == leg]
    if len(rows) > 1:
      steps += rows[-1]["env_steps"] - rows[0]["env_steps"]
      walls += rows[-1]["wall_s"] - rows[0]["wall_s"]
  epoch_sps = [r["training/sps"] for r in curve if "training/sps" in r]
  summary = {"train_s": train_s, "env_steps": curve[-1]["env_steps"] if curve else 0,
             "legs": len(legs),
             "env_steps_per_s": steps / walls if walls > 0 else None,
             # brax's own rate over each training epoch, compiles and evaluations excluded
             "training_sps_median": float(np.median(epoch_sps)) if epoch_sps else None,
             "sps_note": "env steps between each leg's first and last evaluation over the wall "
             "time between them (evaluation episodes included), over all legs",
             "restored_from": display_path(restore) if restore else None, "curve": curve}
  if params is not None:
    summary["actor_params"] = int(sum(np.size(p) for p in jax.tree_util.tree_leaves(params[1])))
  return summary


def training_summary(workdir: str | Path) -> dict:
  """What the last finished :func:`train` in ``workdir`` returned; for a run cut off
  part way, its curve so far (``finished`` false); {} if it never evaluated."""
  workdir = Path(workdir)
  path = workdir / "summary.json"
  if path.exists():
    return json.loads(path.read_text())
  curve = _read_curve(workdir)
  if not curve:
    return {}
  latest = latest_checkpoint(workdir)  # may be past the last evaluation
  return {**_summary(curve, None, None, None), "finished": False,
          "checkpoint_env_steps": int(latest.name) if latest else None}


def network_factory(cfg: Config):
  """brax's PPO network factory with the sizes of ``cfg.ppo`` (trainer and loader share it)."""
  from brax.training.agents.ppo import networks as ppo_networks

  return functools.partial(ppo_networks.make_ppo_networks,
                           policy_hidden_layer_sizes=cfg.ppo.hidden,
                           value_hidden_layer_sizes=cfg.ppo.hidden)


def check_checkpoint(path: Path, hidden: tuple[int, ...], obs_size: int) -> None:
  """Refuses a checkpoint whose networks the config would not rebuild: its network card
  (``ppo_network_config.json``, which brax's PPO checkpointing writes beside the
  parameters) names other hidden layers or another observation size, e.g. a paper-preset
  policy loaded with the quick preset."""
  card = path / "ppo_network_config.json"
  if not card.exists():
    raise FileNotFoundError(f"{path}: no {card.name}, not a brax PPO checkpoint")
  try:
    saved = json.loads(card.read_text())
    kwargs = saved["network_factory_kwargs"]
    found = {"ppo.hidden (actor)": tuple(kwargs["policy_hidden_layer_sizes"]),
             "ppo.hidden (critic)": tuple(kwargs["value_hidden_layer_sizes"]),
             "observation size": saved["observation_size"]}
  except (ValueError, KeyError, TypeError) as e:
    raise ValueError(f"{card}: unreadable network card ({e!r})") from None
  want = {"ppo.hidden (actor)": tuple(hidden), "ppo.hidden (critic)": tuple(hidden),
          "observation size": obs_size}
  wrong = [f"{k} {found[k]} (the config's: {want[k]})" for k in want if found[k] != want[k]]
  if wrong:
    raise ValueError(f"{path}: a policy of another kind: {'; '.join(wrong)}; load it with "
                     "the preset it was trained with")


def _check_policy_rod(workdir: Path, cfg: Config) -> None:
  """Refuses a policy trained on another rod than ``cfg.sim``'s, as its run's record
  (train.json, or the run's config.json) names it: its actions are scaled by u_max, so
  another u_max would silently rescale every command. A directory with neither file has
  no rod to compare."""
  from dlom_jax import config as config_lib
  from dlom_jax.utils import read_json

  for name in (TRAINING_RECORD, "config.json"):
    if (workdir / name).exists():
      saved = read_json(workdir / name, lambda r: isinstance(r, dict) and "sim" in r,
                        "a PPO run's record (no sim section)")
      try:  # a record from before a sim field was added holds its default
        diffs = config_lib.section_differences(saved["sim"], cfg.sim, "sim")
      except config_lib.ConfigError as e:
        raise ValueError(f"{workdir / name}: its sim section is not a rod of this version "
                         f"({e})") from None
      if diffs:
        raise ValueError(f"{workdir}: a policy trained on another rod than this config's "
                         f"(first difference, {name} vs ours: {diffs[0]}); load it with the "
                         "preset and overrides it was trained with")
      return


def load_policy(workdir: str | Path, cfg: Config) -> Callable[[jax.Array], jax.Array]:
  """The newest recorded checkpoint's deterministic policy, ``observation -> u`` in physical units.

  (brax's own ``checkpoint.load_policy`` cannot read back the initialiser names it
  writes in this release, so the networks are rebuilt from the config instead.)
  """
  from brax.training import checkpoint
  from brax.training.acme import running_statistics
  from brax.training.agents.ppo import networks as ppo_networks

  path = latest_checkpoint(workdir)
  if path is None:
    raise FileNotFoundError(f"{workdir}: no PPO checkpoint under checkpoints/")
  obs_size = observation_size(cfg.sim.n_keypoints, cfg.ppo.include_wrench,
                              cfg.ppo.observe_clamped_keypoint)
  check_checkpoint(path, cfg.ppo.hidden, obs_size)
  _check_policy_rod(Path(workdir), cfg)
  check_checkpoint_files(path)
  try:
    params = checkpoint.load(path.absolute())
  except Exception as e:  # orbax raises many types for damaged files
    raise ValueError(f"{path}: cannot restore the PPO checkpoint ({type(e).__name__}: "
                     f"{str(e)[:300]}); it is corrupt or incomplete") from None
  nets = network_factory(cfg)(obs_size, 3, preprocess_observations_fn=running_statistics.normalize)
  make_policy = ppo_networks.make_inference_fn(nets)
  inference = make_policy((params[0], params[1]), deterministic=True)
  u_max = jnp.asarray(cfg.sim.u_max, jnp.float32)

  def policy(obs: jax.Array) -> jax.Array:
    if jnp.shape(obs)[-1:] != (obs_size,):
      raise ValueError(f"observation of shape {jnp.shape(obs)}: this policy reads (..., "
                       f"{obs_size}) (rl.env.observation_size of the config's rod)")
    action, _ = inference(obs, jax.random.PRNGKey(0))
    return jnp.clip(action, -1.0, 1.0) * u_max

  return policy
