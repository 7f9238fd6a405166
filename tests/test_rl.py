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


def test_ppo_trains_checkpoints_and_plays(tmp_path, env, test_cfg, monkeypatch):
  from dlom_jax.control import run_policy_episode
  from dlom_jax.rl import ppo
  rl_env = ppo.make_env(test_cfg, env)
  state = jax.jit(rl_env.reset)(jax.random.PRNGKey(0))
  assert state.obs.shape == (rl_env.observation_size,) == (4 * test_cfg.sim.n_keypoints + 3,)
  stepped = jax.jit(rl_env.step)(state, jnp.ones(3))
  # The reward is the negative keypoint RMSE to the target, as in the paper, and the
  # action in [-1, 1] was scaled to u_max before the simulator clipped it.
  kp, target = np.asarray(stepped.pipeline_state.keypoints), np.asarray(stepped.info["target"])
  rmse = np.sqrt(np.mean(np.sum((kp - target) ** 2, axis=-1)))
  assert float(stepped.reward) == pytest.approx(-rmse, rel=1e-5)
  if not bool(stepped.pipeline_state.ee_clipped):
    np.testing.assert_allclose(np.asarray(stepped.pipeline_state.applied_u),
                               np.asarray(test_cfg.sim.u_max), rtol=1e-4)
  np.testing.assert_allclose(np.asarray(stepped.obs[2 * kp.shape[0]:4 * kp.shape[0]]),
                             target.reshape(-1))
  # Without the clamped keypoint, which never moves, both shapes lose keypoint 0.
  from dlom_jax.rl.env import ShapeControlEnv
  pool = {**{key: np.asarray(v) for key, v in rl_env.pool.items()},
          "ok": np.ones(len(rl_env.pool["qpos"]), bool)}
  short = ShapeControlEnv(env, pool, clamped_keypoint=False, pairs=np.asarray(rl_env.pairs))
  short_state = jax.jit(short.reset)(jax.random.PRNGKey(0))
  k = kp.shape[0]
  assert short_state.obs.shape == (short.observation_size,) == (4 * (k - 1) + 3,)
  full = np.asarray(state.obs)
  np.testing.assert_array_equal(np.asarray(short_state.obs),
                                np.concatenate([full[2:2 * k], full[2 * k + 2:]]))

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
  # Another learning rate would splice two runs into one policy: refused before training.
  faster = dataclasses.replace(test_cfg, ppo=dataclasses.replace(
      test_cfg.ppo, learning_rate=10 * test_cfg.ppo.learning_rate))
  with pytest.raises(ValueError, match="another config .*first: ppo.learning_rate"):
    ppo.train(faster, tmp_path, rl_env)
  # ppo.num_evals=1: brax evaluates after training alone, not also before it.
  longer = dataclasses.replace(test_cfg.ppo, num_timesteps=2 * steps, num_evals=1)
  more = dataclasses.replace(test_cfg, ppo=longer)
  from brax.training import acting
  evaluations, run_evaluation = [], acting.Evaluator.run_evaluation
  monkeypatch.setattr(acting.Evaluator, "run_evaluation",
                      lambda self, *a, **k: evaluations.append(1) or run_evaluation(self, *a, **k))
  # A leg cut off before its first evaluation leaves no finished run's summary behind,
  # which an evaluation-only run would report beside the newer policy.
  from brax.training.agents.ppo import train as ppo_train
  with monkeypatch.context() as m:
    m.setattr(ppo_train, "train", lambda **k: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
      ppo.train(more, tmp_path, rl_env)
    # A new run's record is there before brax saves its first checkpoint.
    with pytest.raises(KeyboardInterrupt):
      ppo.train(test_cfg, tmp_path / "fresh", rl_env)
    assert json.loads((tmp_path / "fresh" / "checkpoints" / ppo.CHECKPOINT_DIGESTS
                       ).read_text()) == {}
  cut = ppo.training_summary(tmp_path)
  assert cut["finished"] is False and cut["env_steps"] == steps
  # brax itself is handed the first leg's checkpoint, not only the summary naming it.
  handed, brax_train = [], ppo_train.train
  with monkeypatch.context() as m:
    m.setattr(ppo_train, "train",
              lambda **k: handed.append(k["restore_checkpoint_path"]) or brax_train(**k))
    resumed = ppo.train(more, tmp_path, rl_env)
  assert handed == [str(first)]
  assert len(evaluations) == 1
  assert resumed["restored_from"].endswith(first.name) and resumed["legs"] == 2
  assert resumed["curve"][:len(summary["curve"])] == summary["curve"]
  assert 2 * steps <= resumed["env_steps"] < 3 * steps
  assert int(ppo.latest_checkpoint(tmp_path).name) == resumed["env_steps"]
  # Every checkpoint's files are recorded as it is saved, and a damaged one is not resumed.
  latest = ppo.latest_checkpoint(tmp_path)
  recorded = json.loads((tmp_path / "checkpoints" / ppo.CHECKPOINT_DIGESTS).read_text())
  assert sorted(recorded) == sorted(p.name for p in (tmp_path / "checkpoints").glob("0*"))
  (latest / "ppo_network_config.json").write_text(
      (latest / "ppo_network_config.json").read_text() + " ")
  with pytest.raises(ValueError, match=f"{latest.name}: its files have changed"):
    ppo.train(more, tmp_path, rl_env)
  (latest / "ppo_network_config.json").write_text(
      (latest / "ppo_network_config.json").read_text()[:-1])
  # A run stopped between saving a checkpoint and recording it: resuming and evaluating
  # take the newest recorded one, not the unverified one (nor refuse the run).
  record = tmp_path / "checkpoints" / ppo.CHECKPOINT_DIGESTS
  record.write_text(json.dumps({k: v for k, v in recorded.items() if k != latest.name}))
  older = max(p for p in (tmp_path / "checkpoints").glob("0*") if p != latest)
  assert ppo.latest_checkpoint(tmp_path) == older
  assert ppo.load_policy(tmp_path, test_cfg) is not None  # not refused as unrecorded
  record.write_text("{}")  # stopped before recording the first: nothing to resume
  assert ppo.latest_checkpoint(tmp_path) is None
  record.write_text(json.dumps({"000000000001": "0" * 64}))
  with pytest.raises(ValueError, match="none of the checkpoints .* is in .*the files were mixed"):
    ppo.latest_checkpoint(tmp_path)
  record.write_text(json.dumps(recorded))

  # A policy of another kind is refused by name, not rebuilt with the config's networks.
  wide = dataclasses.replace(test_cfg, ppo=dataclasses.replace(test_cfg.ppo, hidden=(8, 8)))
  with pytest.raises(ValueError, match=r"another kind: ppo.hidden \(actor\) \(16, 16, 16\) "
                                       r"\(the config's: \(8, 8\)\)"):
    ppo.load_policy(tmp_path, wide)
  no_wrench = dataclasses.replace(test_cfg, ppo=dataclasses.replace(test_cfg.ppo,
                                                                    include_wrench=False))
  with pytest.raises(ValueError, match="observation size"):
    ppo.load_policy(tmp_path, no_wrench)
  # Another rod's (here another u_max, which scales every command) is refused too.
  faster = dataclasses.replace(test_cfg, sim=dataclasses.replace(test_cfg.sim,
                                                                 u_max=(0.5, 0.5, 2.0)))
  with pytest.raises(ValueError, match=r"another rod than this config's .first difference, "
                                       r"train.json vs ours: sim.u_max: "):
    ppo.load_policy(tmp_path, faster)
  from dlom_jax.rl import evaluate
  with pytest.raises(ValueError, match="evaluated, not trained on"):
    evaluate.train_and_evaluate(test_cfg, tmp_path / "eval", policy_dir=tmp_path)
  # What the user named is refused before any work: a --policy with no checkpoint, a
  # --tasks file that is not there (not drawn anew at that path), a workdir whose Table I
  # is another preset's (the RL row would land in it).
  from dlom_jax.control import TaskError
  with pytest.raises(FileNotFoundError, match="--policy .*none: no PPO checkpoint"):
    evaluate.train_and_evaluate(test_cfg, tmp_path / "eval", train=False,
                                policy_dir=tmp_path / "none")
  with pytest.raises(TaskError, match="none.npz: no such task file"):
    evaluate.train_and_evaluate(test_cfg, tmp_path / "eval", train=False, policy_dir=tmp_path,
                                tasks_path=tmp_path / "none.npz")
  assert not (tmp_path / "none.npz").exists()
  other = tmp_path / "other_preset"
  other.mkdir()
  (other / "shape_control.json").write_text(json.dumps(
      {"preset": "paper", "settings": [], "suites": {}, "table": {}}))
  with pytest.raises(ValueError, match="holds the 'paper' preset's Table I, and this run is "
                                       "'test''s"):
    evaluate.train_and_evaluate(test_cfg, other, train=False, policy_dir=tmp_path)
  # --policy RUN: RUN's newest policy and training are reported, and RUN is only read.
  (tmp_path / "eval").mkdir(exist_ok=True)
  (tmp_path / "eval" / "config.json").write_text("shape_control's")
  before = sorted((p, p.stat().st_mtime_ns) for p in tmp_path.rglob("*")
                  if "eval" not in p.relative_to(tmp_path).parts)
  seen = []
  monkeypatch.setattr(evaluate.tasks_lib, "open_or_make_suites", lambda *a: {})
  monkeypatch.setattr(evaluate, "evaluate_policy",
                      lambda cfg, sim, policy, suites: seen.append(policy) or {})
  out = evaluate.train_and_evaluate(test_cfg, tmp_path / "eval", train=False,
                                    policy_dir=tmp_path)
  assert len(seen) == 1 and out["training"] == json.loads(json.dumps(resumed))
  assert out["checkpoint"].endswith(ppo.latest_checkpoint(tmp_path).name)
  assert (tmp_path / "eval" / "ppo.json").exists()
  # Its config goes beside ppo.json; the table's config.json stays the table's.
  assert json.loads((tmp_path / "eval" / "ppo_config.json").read_text())["name"] == "test"
  assert (tmp_path / "eval" / "config.json").read_text() == "shape_control's"
  assert sorted((p, p.stat().st_mtime_ns) for p in tmp_path.rglob("*")
                if "eval" not in p.relative_to(tmp_path).parts) == before
  policy = ppo.load_policy(tmp_path, test_cfg)
  act = jax.jit(policy)
  actions = np.stack([np.asarray(act(state.obs)), np.asarray(act(stepped.obs + 0.1))])
  u_max = np.asarray(test_cfg.sim.u_max)
  assert np.isfinite(actions).all() and (np.abs(actions) <= u_max + 1e-6).all()
  assert np.abs(actions[0] - actions[1]).max() > 0  # depends on what it sees
  out = jax.jit(lambda s, t: run_policy_episode(env, policy, s, t, n_steps=3))(
      state.pipeline_state, state.info["target"])
  assert out["rmse"].shape == (3,) and np.isfinite(np.asarray(out["rmse"])).all()


def test_brax_num_evals_keeps_the_spacing_over_legs_and_honours_one():
  from dlom_jax.rl.ppo import brax_num_evals
  assert brax_num_evals(11, 100, 100) == 11  # ten iterations and the evaluation before
  assert brax_num_evals(11, 50, 100) == 6  # half the steps left: half the iterations
  assert brax_num_evals(11, 1, 100) == 2  # at least one iteration
  assert brax_num_evals(1, 100, 100) == brax_num_evals(1, 10, 100) == 1


def test_the_committed_paper_policy_loads_acts_and_refuses_another_preset(tmp_path):
  """pretrained/ppo, the paper-preset policy of results/ppo.json: it rebuilds from the
  paper config, acts within the command limits on what it sees, and a preset with other
  networks is refused by name."""
  from pathlib import Path
  from dlom_jax.config import get_preset
  from dlom_jax.control.tasks import load_suites
  from dlom_jax.rl import ppo
  from dlom_jax.rl.env import observation_size
  root = Path(__file__).resolve().parent.parent / "pretrained" / "ppo"
  paper = get_preset("paper")
  assert ppo.latest_checkpoint(root).name == "000005160960"
  policy = jax.jit(jax.vmap(ppo.load_policy(root, paper)))
  # Its observations on the paper suite's tasks: the start's keypoints, the target's and
  # the start's wrench (dlom_jax.control.strategies.policy_observation).
  suite = load_suites(root.parent.parent / "results" / "tasks_paper.npz", paper)["paper"]
  n = len(suite)
  here = suite.start_keypoints.reshape(n, -1)
  obs = np.concatenate([here, suite.target_keypoints.reshape(n, -1), suite.start_wrench], 1)
  assert obs.shape[1] == observation_size(paper.sim.n_keypoints, paper.ppo.include_wrench)
  u = np.asarray(policy(jnp.asarray(obs)))
  u_max = np.asarray(paper.sim.u_max)
  assert np.isfinite(u).all() and (np.abs(u) <= u_max + 1e-6).all()
  assert len({tuple(np.round(x, 4)) for x in u}) > n // 2  # each task its own command
  # With the target its own start, it holds nearly still; far off, it moves.
  still = np.asarray(policy(jnp.asarray(np.concatenate([here, here, suite.start_wrench], 1))))
  assert np.abs(still).mean() < 0.5 * np.abs(u).mean()
  # Why 5 mm of keypoint noise stops it (docs/control.md, robustness): the clamped end's
  # keypoint never moves in training, so its normaliser's scale sits at brax's floor, and
  # noise there alone saturates the commands, where the same noise elsewhere barely moves them.
  from brax.training import checkpoint
  scale = np.asarray(checkpoint.load(ppo.latest_checkpoint(root).absolute())[0].std)
  k2 = 2 * paper.sim.n_keypoints
  np.testing.assert_array_equal(scale[[0, 1, k2, k2 + 1]], np.float32(1e-6))
  assert scale[2:k2].min() > 1e-3
  noise = np.random.default_rng(0).normal(0.0, 5e-3, here.shape)
  on_clamp, elsewhere = noise * (np.arange(k2) < 2), noise * (np.arange(k2) >= 2)
  act = lambda dx: np.asarray(policy(jnp.asarray(obs + np.pad(dx, ((0, 0), (0, k2 + 3))))))
  assert (np.abs(act(on_clamp)) >= 0.999 * u_max).mean() > 0.9
  assert (np.abs(act(elsewhere) - u) / u_max).mean() < 0.1
  # With the clamped end's known position in its place (ppo.known_clamped_keypoint), the
  # same noise on every keypoint moves the commands no more than the noise elsewhere does.
  from types import SimpleNamespace
  from dlom_jax.control.strategies import policy_observation
  noisy = (here + noise).reshape(n, -1, 2)
  known = np.stack([policy_observation(SimpleNamespace(keypoints=noisy[i],
                                                       wrench=suite.start_wrench[i]),
                                       suite.target_keypoints[i], known_clamp=True)
                    for i in range(n)])
  assert (np.abs(np.asarray(policy(jnp.asarray(known))) - u) / u_max).mean() < 0.1
  with pytest.raises(ValueError, match=r"another kind: ppo.hidden \(actor\) \(512, 512, 512\)"):
    ppo.load_policy(root, get_preset("quick"))
  without = dataclasses.replace(paper, ppo=dataclasses.replace(
      paper.ppo, observe_clamped_keypoint=False))  # it was trained with that keypoint
  with pytest.raises(ValueError, match=r"observation size 47 \(the config's: 43\)"):
    ppo.load_policy(root, without)
  with pytest.raises(ValueError, match=r"another rod .*config.json vs ours: sim.u_max: "
                                       r"\[0.05, 0.05, 0.2\] vs \[0.5, 0.5, 1.0\]"):
    ppo.load_policy(root, dataclasses.replace(paper, sim=dataclasses.replace(
        paper.sim, u_max=(0.5, 0.5, 1.0))))
  with pytest.raises(ValueError, match=r"observation of shape \(46,\): this policy reads "
                                       r"\(\.\.\., 47\)"):
    policy(jnp.asarray(obs[:, 1:]))  # vmapped: each row is seen alone
  # A truncated copy: the damaged file is named as such, not left to orbax's own message.
  import shutil
  copy = tmp_path / "ppo"
  shutil.copytree(root / "checkpoints", copy / "checkpoints")
  # One flipped bit in a weight file, which orbax would load as a wrong weight unwarned,
  # is refused by the digest recorded beside the checkpoint.
  data = max((f for f in copy.rglob("*") if f.is_file() and "/d/" in f.as_posix()),
             key=lambda f: f.stat().st_size)
  original = data.read_bytes()
  flipped = bytearray(original)
  flipped[len(flipped) // 2] ^= 1
  data.write_bytes(bytes(flipped))
  with pytest.raises(ValueError, match="its files have changed since training saved them"):
    ppo.load_policy(copy, paper)
  data.write_bytes(original)
  ppo.load_policy(copy, paper)
  # A truncated file, without the record (a directory from before it), is named too.
  (copy / "checkpoints" / ppo.CHECKPOINT_DIGESTS).unlink()
  metadata = next(copy.rglob("_METADATA"))
  metadata.write_bytes(metadata.read_bytes()[:100])
  with pytest.raises(ValueError, match="cannot restore the PPO checkpoint .* corrupt or "
                                       "incomplete"):
    ppo.load_policy(copy, paper)


def test_the_brax_shim_is_scoped_to_brax_calls():
  code = ("import jax; had = 'device_put_replicated' in vars(jax); "
          "import dlom_jax.rl, dlom_jax.rl.ppo, dlom_jax.rl.evaluate; "
          "assert ('device_put_replicated' in vars(jax)) == had, 'patched at import'; "
          "cm = dlom_jax.rl.brax_compat(); cm.__enter__(); "
          "assert hasattr(jax, 'device_put_replicated'); cm.__exit__(None, None, None); "
          "assert ('device_put_replicated' in vars(jax)) == had, 'left patched'")
  subprocess.run([sys.executable, "-c", code], check=True)
