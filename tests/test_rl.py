"""The PPO baseline's pipeline on the test preset: brax trains, checkpoints and plays."""

import dataclasses
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("brax")


def test_base_install_imports_no_brax():
  # Everything but dlom_jax.rl works without the rl extra.
  code = ("import sys; import dlom_jax.control, dlom_jax.models, dlom_jax.data, "
          "dlom_jax.control.benchmark, dlom_jax.control.sweep, dlom_jax.pipeline; "
          "assert 'brax' not in sys.modules, 'brax imported'")
  subprocess.run([sys.executable, "-c", code], check=True)


def test_ppo_trains_checkpoints_and_plays(tmp_path, env, test_cfg):
  from dlom_jax.control import run_policy_episode
  from dlom_jax.rl import ppo
  rl_env = ppo.make_env(test_cfg, env)
  state = jax.jit(rl_env.reset)(jax.random.PRNGKey(0))
  assert state.obs.shape == (rl_env.observation_size,) == (4 * test_cfg.sim.n_keypoints + 3,)
  stepped = jax.jit(rl_env.step)(state, jnp.ones(3))
  assert float(stepped.reward) < 0 and np.isfinite(np.asarray(stepped.obs)).all()

  summary = ppo.train(test_cfg, tmp_path, rl_env)
  steps = summary["env_steps"]
  assert steps >= test_cfg.ppo.num_timesteps
  last = summary["curve"][-1]
  losses = [v for k, v in last.items() if k.startswith("training/") and "loss" in k]
  assert losses and np.isfinite(losses).all(), last
  first = ppo.latest_checkpoint(tmp_path)
  assert first is not None and int(first.name) == summary["env_steps"]
  assert ppo.training_summary(tmp_path) == json.loads(json.dumps(summary))  # for --eval-only
  # Run again, it has nothing left to do; asked for more, it goes on from its checkpoint
  # and trains only the steps still to do, counting them on from the first run's.
  assert ppo.train(test_cfg, tmp_path, rl_env)["curve"] == summary["curve"]
  longer = dataclasses.replace(test_cfg.ppo, num_timesteps=2 * steps)
  more = dataclasses.replace(test_cfg, ppo=longer)
  resumed = ppo.train(more, tmp_path, rl_env)
  assert resumed["restored_from"].endswith(first.name) and resumed["legs"] == 2
  assert resumed["curve"][:len(summary["curve"])] == summary["curve"]
  assert 2 * steps <= resumed["env_steps"] < 3 * steps
  assert int(ppo.latest_checkpoint(tmp_path).name) == resumed["env_steps"]

  policy = ppo.load_policy(tmp_path, test_cfg)
  act = jax.jit(policy)
  actions = np.stack([np.asarray(act(state.obs)), np.asarray(act(stepped.obs + 0.1))])
  u_max = np.asarray(test_cfg.sim.u_max)
  assert np.isfinite(actions).all() and (np.abs(actions) <= u_max + 1e-6).all()
  assert np.abs(actions[0] - actions[1]).max() > 0  # depends on what it sees
  out = jax.jit(lambda s, t: run_policy_episode(env, policy, s, t, n_steps=3))(
      state.pipeline_state, state.info["target"])
  assert out["rmse"].shape == (3,) and np.isfinite(np.asarray(out["rmse"])).all()
