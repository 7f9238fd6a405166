"""The force-space planner and the gradient MPC solver."""

import dataclasses
import functools
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlom_jax.config import get_preset
from dlom_jax.control import (force_waypoints, model_loop, optimise_actions, plan_errors,
                              plan_waypoints, run_task, shape_error)
from dlom_jax.models import dynamics, load_model
from dlom_jax.sim import DLOEnv

PRETRAINED = Path(__file__).resolve().parent.parent / "pretrained" / "transformers"


def test_force_waypoints_interpolate_linearly():
  w0, w1 = jnp.array([0.0, 1.0, -2.0]), jnp.array([4.0, -3.0, 2.0])
  way = np.asarray(force_waypoints(w0, w1, 4))
  np.testing.assert_allclose(way, [[1, 0, -1], [2, -1, 0], [3, -2, 1], [4, -3, 2]], atol=1e-6)


def test_run_episodes_refuses_a_hyper_or_resume_the_program_would_misread(tmp_path):
  """A hand-built Hyper past the program's solver bounds would run fewer steps (cut to the
  bound) or another solver (the index clamped), and a resume file without a fingerprint
  would match any run's: each is refused before the program starts."""
  from dlom_jax.control.strategies import EpisodesProgram, Setting, run_episodes, stack_settings

  class Started(Exception):
    pass

  def init(*a, **k):
    raise Started

  sgd = Setting("p", 0.1, 2, 1, 5, 0.0, "sgd")
  program = EpisodesProgram(init, None, 1, 1, 5, (sgd,), ("sgd",), 2, 1)
  hyper = program.hyper([sgd])
  targets = jnp.zeros((1, 5, 2))
  with pytest.raises(Started):  # what the program was built for goes through
    run_episodes(program, None, targets, hyper)
  with pytest.raises(ValueError, match=r"grad_steps=\[50\] exceeds the program's 2"):
    run_episodes(program, None, targets, hyper.replace(grad_steps=jnp.asarray([50])))
  with pytest.raises(ValueError, match=r"optimizer=\[1\] exceeds the program's 0"):
    run_episodes(program, None, targets, hyper.replace(optimizer=jnp.asarray([1])))
  with pytest.raises(ValueError, match="without a fingerprint"):
    run_episodes(program, None, targets, hyper, resume=tmp_path / "r.npz")
  # Targets that are not one (K, 2) shape per start, or not finite, are named.
  from types import SimpleNamespace
  two = SimpleNamespace(keypoints=jnp.zeros((2, 5, 2)))
  with pytest.raises(ValueError, match=r"targets of shape \(1, 5, 2\): expected \(B, K, 2\) "
                                       r"= \(2, 5, 2\), one per start"):
    run_episodes(program, two, targets, hyper)
  with pytest.raises(ValueError, match=r"targets of shape \(5, 2\): expected \(B, K, 2\)"):
    run_episodes(program, None, targets[0], hyper)
  with pytest.raises(ValueError, match=r"targets \[1\]: not finite"):
    run_episodes(program, two, jnp.zeros((2, 5, 2)).at[1, 3, 0].set(jnp.nan), hyper)
  # Index 0 is in range for both, but it is SGD in the settings' own order and Adam in the
  # program's: a Hyper stacked in another order than the program's is refused.
  adam = Setting("q", 0.01, 2, 1, 5, 0.0, "adam")
  both = EpisodesProgram(init, None, 1, 1, 5, (sgd, adam), ("adam", "sgd"), 2, 1)
  with pytest.raises(Started):
    run_episodes(both, None, targets, both.hyper([sgd, adam]))
  with pytest.raises(Started):  # its settings' own optimizers lead a program's tuple
    run_episodes(EpisodesProgram(init, None, 1, 1, 5, (sgd,), ("sgd", "adam"), 2, 1), None,
                 targets, stack_settings([sgd]))
  with pytest.raises(ValueError, match=r"index is into \('sgd', 'adam'\), the program runs "
                                       r"\('adam', 'sgd'\)"):
    run_episodes(both, None, targets, stack_settings([sgd, adam]))


def test_a_refused_run_leaves_the_directorys_config(tmp_path):
  """Table I, the sweep and the handover study read their inputs before writing their
  config: a task file of another config (or, here, models missing) is refused, and
  config.json still describes the results already in the directory."""
  from dlom_jax import cli, config
  from dlom_jax.control import TaskError, benchmark, handover, sweep, tasks
  from dlom_jax.train.trainer import CheckpointError
  a = get_preset("test").validate()
  z = lambda *s: np.zeros(s, np.float32)  # noqa: E731
  suite = lambda n: tasks.TaskSuite(n, z(1, 3), z(1, 3), z(1, 3), z(1, 5, 2), z(1, 3),  # noqa: E731
                                    z(1, 5, 2), z(1, 3), z(1, 3), np.ones(1, bool), z(1))
  tasks.save_suites(tmp_path / "tasks.npz", {"paper": suite("paper"),
                                             "extended": suite("extended")}, a)
  written = cli.write_config(a, tmp_path).read_text()
  b = config.apply_overrides(get_preset("test"), ["--control.tasks.seed=7"]).validate()
  for run in (lambda: sweep.sweep(b, tmp_path),
              lambda: benchmark.shape_control(b, tmp_path, bench=False),
              lambda: handover.handover_study(b, tmp_path, tmp_path / "tasks.npz",
                                              tmp_path / "policy")):
    with pytest.raises((TaskError, CheckpointError), match="drawn for a different|no card"):
      run()
    assert (tmp_path / "config.json").read_text() == written


def test_truncated_files_and_a_missing_suite_are_named(tmp_path):
  from dlom_jax.control import TaskError, headroom, sweep, tasks
  cfg = get_preset("test").validate()
  z = lambda *s: np.zeros(s, np.float32)  # noqa: E731
  suite = tasks.TaskSuite("extended", z(1, 3), z(1, 3), z(1, 3), z(1, 5, 2), z(1, 3),
                          z(1, 5, 2), z(1, 3), z(1, 3), np.ones(1, bool), z(1))
  tasks.save_suites(tmp_path / "tasks.npz", {"extended": suite}, cfg)
  (tmp_path / "cut.npz").write_bytes(b"PK\x03\x04" + b"\0" * 20)  # a zip cut short
  (tmp_path / "run.json").write_text("{}")
  for bad in ("cut.npz", "run.json"):
    with pytest.raises(ValueError, match=f"{bad}: not a resume file of the closed loop"):
      headroom.extract_stalled(tmp_path / bad, tmp_path / "tasks.npz", cfg, suite="extended")
  with pytest.raises(ValueError, match="cut.npz: not a states file"):
    headroom.load_states(tmp_path / "cut.npz")
  # The sweep's suite (control.sweep_suite, paper) is not in this task file.
  with pytest.raises(TaskError, match=r"no paper suite among the task file's \['extended'\]"):
    sweep.sweep(cfg, tmp_path)


def test_stalled_states_are_the_failed_episodes_on_their_settings_target(tmp_path):
  """extract_stalled reads each setting's waypoint count from the resume file: an episode
  still on an intermediate waypoint is not taken for one stalled on the target, even where
  no episode of the setting reached its target."""
  from dlom_jax.control import closed_loop, headroom, tasks
  cfg = get_preset("test").validate()
  k, h, t, n = cfg.sim.n_keypoints, cfg.dynamics.history, 4, cfg.control.n_steps
  rng = np.random.default_rng(0)
  z = lambda *s: np.zeros(s, np.float32)  # noqa: E731
  targets = rng.normal(scale=0.05, size=(3, k, 2)).astype(np.float32)
  tasks.save_suites(tmp_path / "tasks.npz", {"paper": tasks.TaskSuite(
      "paper", z(3, 3), z(3, 3), z(3, 3), z(3, k, 2), z(3, 3), targets, z(3, 3), z(3, 3),
      np.ones(3, bool), z(3))}, cfg)
  # Setting 0 plans 3 waypoints, setting 1 one. Tasks 0 and 1 fail, task 2 succeeds.
  shapes = targets[None] + np.array([0.1, 0.1, 0.0], np.float32)[None, :, None, None]
  shapes = np.repeat(shapes, 2, axis=0)
  rmse = np.asarray(jax.vmap(jax.vmap(closed_loop.shape_rmse), (0, None))(shapes, targets))
  file = {"done": np.asarray(n), "carry/history": rng.normal(size=(2, 3, h, k, 2)),
          "carry/past_actions": z(2, 3, h - 1, 3), "carry/obs.ee_pose": z(2, 3, 3),
          "carry/obs.keypoints": shapes, "carry/actions": rng.normal(size=(2, 3, t, 3)),
          "carry/waypoint": np.array([[1, 2, 1], [0, 0, 0]]),
          "out/rmse": np.repeat(rmse[..., None], n, axis=-1), "out/predicted": z(2, 3, n),
          "hyper/n_waypoints": np.array([3, 1])}
  np.savez(tmp_path / "resume.npz", **file)
  first = headroom.extract_stalled(tmp_path / "resume.npz", tmp_path / "tasks.npz", cfg, 0)
  np.testing.assert_array_equal(first["task"], [1])  # task 0 is still on waypoint 1
  np.testing.assert_array_equal(first["history"], file["carry/history"][0, [1]])
  np.testing.assert_array_equal(first["goal"], targets[[1]])
  np.testing.assert_allclose(first["final_rmse_mm"], 1e3 * rmse[0, [1]], rtol=1e-6)
  # Setting 1's target is waypoint 0.
  second = headroom.extract_stalled(tmp_path / "resume.npz", tmp_path / "tasks.npz", cfg, 1)
  np.testing.assert_array_equal(second["task"], [0, 1])
  np.testing.assert_array_equal(second["actions"], file["carry/actions"][1, :2])
  # Setting 0 again, where no episode reached waypoint 2: none is on its target.
  file["carry/waypoint"] = np.array([[1, 1, 1], [0, 0, 0]])
  np.savez(tmp_path / "resume.npz", **file)
  assert headroom.extract_stalled(tmp_path / "resume.npz", tmp_path / "tasks.npz",
                                  cfg, 0)["task"].size == 0
  del file["hyper/n_waypoints"]
  np.savez(tmp_path / "old.npz", **file)
  with pytest.raises(ValueError, match="old.npz: no hyper/n_waypoints in it"):
    headroom.extract_stalled(tmp_path / "old.npz", tmp_path / "tasks.npz", cfg)


def test_tension_guard_stops_only_the_outward_pull_of_a_taut_rod():
  from dlom_jax.control.closed_loop import tension_guard
  guard = jax.jit(tension_guard, static_argnums=3)
  pose = jnp.array([0.6, 0.8, 1.0])  # the clamp-to-gripper direction is (0.6, 0.8)
  slack, taut = jnp.array([0.01, -0.01, 0.0]), jnp.array([-3.0, 4.0, 0.0])
  outward = jnp.array([0.03, 0.04, 0.1])  # 0.05 m/s away from the clamp, and a turn
  np.testing.assert_allclose(guard(outward, pose, slack, 1.0), outward)  # slack: untouched
  np.testing.assert_allclose(guard(outward, pose, taut, 1.0), [0, 0, 0.1], atol=1e-7)
  sideways_out = jnp.array([0.05, 0.0, -0.1])  # 0.03 out, 0.04 along the tangent (0.8, -0.6)
  np.testing.assert_allclose(guard(sideways_out, pose, taut, 1.0), [0.032, -0.024, -0.1],
                             atol=1e-7)
  inward = -outward
  np.testing.assert_allclose(guard(inward, pose, taut, 1.0), inward)  # may always come back
  np.testing.assert_allclose(guard(outward, pose, taut, 10.0), outward)  # 5 N is below 10 N


def test_planner_ends_on_the_target():
  env = DLOEnv(get_preset("paper").sim)
  start, goal = env.reset(bend=1.5, forward=False), env.reset(bend=-2.5, forward=False)
  p2ft, p_params = load_model(PRETRAINED / "p2ft")
  f2pt, f_params = load_model(PRETRAINED / "f2pt")
  plan = jax.jit(lambda target, wrench: plan_waypoints(p2ft, p_params, f2pt, f_params, target,
                                                       wrench, 4))
  shapes = np.asarray(plan(goal.keypoints, start.wrench))
  assert shapes.shape == (4, 11, 2) and np.isfinite(shapes).all()
  np.testing.assert_array_equal(shapes[-1], np.asarray(goal.keypoints))
  # The first waypoint lies between the two shapes at the grasped end, nearer the start.
  tip0, tip1, tipw = (np.asarray(start.keypoints)[-1], np.asarray(goal.keypoints)[-1],
                      shapes[0, -1])
  assert np.linalg.norm(tipw - tip0) < np.linalg.norm(tip1 - tip0)
  # The target's wrench, when the caller has it, is used in place of P2FT's.
  target_wrench = p2ft.predict(p_params, goal.keypoints.reshape(-1))
  given = jax.jit(lambda w: plan_waypoints(p2ft, p_params, f2pt, f_params, goal.keypoints,
                                           start.wrench, 4, target_wrench=w))
  np.testing.assert_allclose(np.asarray(given(target_wrench)), shapes, atol=1e-5)
  np.testing.assert_allclose(np.asarray(given(start.wrench))[:3],
                             np.broadcast_to(f2pt.predict(f_params, start.wrench).reshape(11, 2),
                                             (3, 11, 2)), atol=1e-5)


def test_anchored_planner_runs_from_the_measured_shape_to_the_target():
  env = DLOEnv(get_preset("paper").sim)
  start, goal = env.reset(bend=1.5, forward=False), env.reset(bend=-2.5, forward=False)
  p2ft, p_params = load_model(PRETRAINED / "p2ft")
  f2pt, f_params = load_model(PRETRAINED / "f2pt")
  plan = jax.jit(lambda anchor, n: plan_waypoints(
      p2ft, p_params, f2pt, f_params, goal.keypoints, start.wrench, n, 8,
      start=start.keypoints, anchor=anchor))
  paper, anchored = np.asarray(plan(0.0, 4)), np.asarray(plan(1.0, 4))
  np.testing.assert_allclose(paper, np.asarray(plan_waypoints(
      p2ft, p_params, f2pt, f_params, goal.keypoints, start.wrench, 4, 8)), atol=1e-5)
  np.testing.assert_array_equal(anchored[3:], np.broadcast_to(goal.keypoints, (5, 11, 2)))
  # The correction is F2PT's residual at the two ends, interpolated like the wrenches.
  ends = np.asarray(f2pt.predict(f_params, jnp.stack([
      start.wrench, p2ft.predict(p_params, goal.keypoints.reshape(-1))]))).reshape(2, 11, 2)
  frac = np.arange(1, 4)[:, None, None] / 4
  fix = (1 - frac) * (np.asarray(start.keypoints) - ends[0]) + frac * (
      np.asarray(goal.keypoints) - ends[1])
  np.testing.assert_allclose(anchored[:3], paper[:3] + fix, atol=1e-5)
  # One waypoint and no correction: with n = 1 both planners give the target alone.
  np.testing.assert_array_equal(np.asarray(plan(1.0, 1)), np.asarray(plan(0.0, 1)))


@pytest.fixture(scope="module")
def problem(test_cfg, untrained_dynamics):
  cfg = test_cfg.dynamics
  k = test_cfg.sim.n_keypoints
  model, params = untrained_dynamics
  line = jnp.stack([jnp.linspace(0, 0.8, k), jnp.zeros(k)], axis=-1)
  history = jnp.repeat(line[None], cfg.history, axis=0)
  past = jnp.zeros((cfg.history - 1, 3))
  pose = jnp.array([0.8, 0.0, 0.0])
  # Reachable in 8 steps at u_max: the grasped end moves by (-0.02, 0.03) m.
  target = line + jnp.array([[0.0, 0.0]] + [[-0.005 * i, 0.0075 * i] for i in range(1, k)])
  u_max = jnp.asarray(test_cfg.sim.u_max)
  return model, params, history, past, pose, target, u_max


def test_mpc_reduces_the_shape_error_within_bounds(problem):
  model, params, history, past, pose, target, u_max = problem
  actions = jnp.zeros((12, 3))
  horizon = jnp.asarray(8)
  before = shape_error(model, params, history, past, pose, actions, target, horizon)
  solve = jax.jit(lambda lr, n: optimise_actions(model, params, history, past, pose, actions,
                                                 target, horizon, lr, n, u_max, max_steps=30))
  after_actions, _ = solve(jnp.asarray(1.0), jnp.asarray(30))
  after = shape_error(model, params, history, past, pose, after_actions, target, horizon)
  assert float(after) < 0.5 * float(before), (before, after)
  assert (np.abs(np.asarray(after_actions)) <= np.asarray(u_max) + 1e-7).all()
  # Actions past the live horizon have no gradient and stay as they were.
  np.testing.assert_array_equal(np.asarray(after_actions[8:]), 0.0)
  grad = jax.grad(lambda u: shape_error(model, params, history, past, pose, u, target,
                                        horizon))(after_actions)
  np.testing.assert_array_equal(np.asarray(grad[8:]), 0.0)
  # No gradient steps leave the actions unchanged.
  unchanged, _ = solve(jnp.asarray(0.05), jnp.asarray(0))
  np.testing.assert_array_equal(np.asarray(unchanged), np.asarray(actions))


def test_mpc_vmaps_over_hyperparameters(problem):
  model, params, history, past, pose, target, u_max = problem
  actions = jnp.zeros((12, 3))

  def solve(lr, n, horizon):
    return optimise_actions(model, params, history, past, pose, actions, target, horizon, lr, n,
                            u_max, max_steps=10)[0]

  lrs, ns, hs = jnp.array([0.01, 0.05, 0.05]), jnp.array([10, 10, 4]), jnp.array([8, 8, 12])
  batched = jax.jit(jax.vmap(solve, in_axes=(0, 0, 0)))(lrs, ns, hs)
  for i in range(3):
    single = jax.jit(solve)(lrs[i], ns[i], hs[i])
    np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(single), atol=1e-6)
  with pytest.raises(ValueError, match="optimizer 'lbfgs'"):
    optimise_actions(model, params, history, past, pose, actions, target, jnp.asarray(8),
                     0.1, 1, u_max, max_steps=1, optimizer="lbfgs")


def test_plan_errors_follow_the_mpc_solve_step_by_step(problem):
  from dlom_jax.control.headroom import parse_solvers
  model, params, history, past, pose, target, u_max = problem
  actions, horizon = jnp.zeros((12, 3)), jnp.asarray(8)
  for optimizer in ("sgd", "adam"):
    errors = np.asarray(jax.jit(lambda: plan_errors(
        model, params, history, past, pose, actions, target, horizon, 0.5, 4, u_max,
        optimizer))())
    assert errors.shape == (5,) and np.isfinite(errors).all()
    # Its first entry is the plan as given; its last is where the MPC's own solve ends.
    assert errors[0] == pytest.approx(float(shape_error(model, params, history, past, pose,
                                                        actions, target, horizon)), rel=1e-5)
    solved, before_last = optimise_actions(model, params, history, past, pose, actions, target,
                                           horizon, 0.5, 4, u_max, max_steps=4,
                                           optimizer=optimizer)
    assert errors[3] == pytest.approx(float(before_last), rel=1e-4)
    assert errors[4] == pytest.approx(float(shape_error(model, params, history, past, pose,
                                                        solved, target, horizon)), rel=1e-4)
  assert errors[-1] < errors[0]
  assert parse_solvers("sgd:0.1,adam:1e-2") == [("sgd", 0.1), ("adam", 0.01)]
  for bad in ("lbfgs:1", "sgd:0", "sgd:-1", "adam:inf", "adam:nan", "adam:abc", "adam"):
    with pytest.raises(ValueError, match=f"--solvers: '{bad}'; write optimizer:learning_rate"):
      parse_solvers(bad)
  from dlom_jax.control.strategies import Setting
  with pytest.raises(ValueError, match="learning_rate=inf must be finite and > 0"):
    Setting("p", float("inf"), 2, 1, 5, 0.0, "sgd")
  with pytest.raises(ValueError, match="setting 'p': optimizer 'adamx', choose one of"):
    Setting("p", 0.1, 2, 1, 5, 0.0, "adamx")


def test_model_loop_executes_each_solve_in_the_learned_model(problem):
  model, params, history, past, pose, target, u_max = problem
  actions = jnp.zeros((8, 3))
  errors = np.asarray(jax.jit(lambda: model_loop(
      model, params, history, past, pose, actions, target, 8, 0.5, 2, u_max, 3, "adam"))())
  assert errors.shape == (3,) and np.isfinite(errors).all()
  # Its first control step: the MPC's solve, then that plan's first action in the model.
  solved, _ = optimise_actions(model, params, history, past, pose, actions, target,
                               jnp.asarray(8), 0.5, 2, u_max, max_steps=2, optimizer="adam")
  nxt = model.rollout(params, history, past, pose, solved[:1])[0]
  assert errors[0] == pytest.approx(float(jnp.sum(jnp.square(nxt - target))), rel=1e-4)
  # Its second: the model's new state, the warm-started rest, a horizon one step shorter.
  history2 = jnp.concatenate([history[1:], nxt[None]])
  past2 = jnp.concatenate([past[1:], solved[:1]])
  pose2 = pose + solved[0] * model.dt
  solved2, _ = optimise_actions(model, params, history2, past2, pose2,
                                jnp.concatenate([solved[1:], jnp.zeros((1, 3))]), target,
                                jnp.asarray(7), 0.5, 2, u_max, max_steps=2, optimizer="adam")
  nxt2 = model.rollout(params, history2, past2, pose2, solved2[:1])[0]
  assert errors[1] == pytest.approx(float(jnp.sum(jnp.square(nxt2 - target))), rel=1e-4)


def test_start_states_are_the_closed_loops_start(tmp_path, test_cfg, monkeypatch,
                                                 untrained_dynamics):
  from dlom_jax.control.tasks import ARRAYS, TaskSuite, save_suites
  from dlom_jax.control.headroom import load_states, save_states, start_states
  k, rng = test_cfg.sim.n_keypoints, np.random.default_rng(0)
  arrays = {f: rng.normal(size=(2, *shape)).astype(np.float32) for f, shape in (
      ("start_qpos", (3,)), ("start_qvel", (3,)), ("start_ee_pose", (3,)),
      ("start_keypoints", (k, 2)), ("start_wrench", (3,)), ("target_keypoints", (k, 2)),
      ("target_wrench", (3,)), ("target_ee_pose", (3,)), ("initial_rmse", ()))}
  arrays["large"] = np.array([True, False])
  assert set(arrays) == set(ARRAYS)
  save_suites(tmp_path / "tasks.npz", {"paper": TaskSuite(name="paper", **arrays)}, test_cfg)
  states = start_states(tmp_path / "tasks.npz", test_cfg)
  h, t = test_cfg.dynamics.history, test_cfg.control.steps_per_waypoint
  from types import SimpleNamespace
  from dlom_jax.control import episode_init
  from dlom_jax.control.closed_loop import Observation
  at_rest = SimpleNamespace(observe=lambda s: Observation(jnp.asarray(s), None, None, None))
  carry = episode_init(at_rest, arrays["start_keypoints"][1], h, t)
  np.testing.assert_array_equal(states["history"][1], carry.history)
  np.testing.assert_array_equal(states["past_actions"][1], carry.past_actions)
  np.testing.assert_array_equal(states["actions"][1], carry.actions)
  np.testing.assert_array_equal(states["goal"], arrays["target_keypoints"])
  np.testing.assert_array_equal(states["ee_pose"], arrays["start_ee_pose"])
  np.testing.assert_allclose(states["final_rmse_mm"], 1e3 * arrays["initial_rmse"], rtol=1e-6)
  save_states(tmp_path / "starts.npz", states, {"from": "task starts"})
  assert load_states(tmp_path / "starts.npz")[1] == {"from": "task starts"}
  with pytest.raises(ValueError, match="'extended'"):
    start_states(tmp_path / "tasks.npz", test_cfg, "extended")
  # Plans solved from the starts report the start's distance as such: no closed loop ran.
  from dlom_jax.control import headroom
  from dlom_jax.sim.env import Workspace
  model, params = untrained_dynamics
  untrained = model.for_plant(Workspace.of(test_cfg.sim)), params
  monkeypatch.setattr(headroom, "load_dynamics", lambda cfg, d=None: untrained)
  result = headroom.write_headroom(test_cfg, tmp_path / "starts.npz", tmp_path / "plans",
                                   [("adam", 0.01)], 1)
  assert result["start_rmse_mm"] == pytest.approx(np.round(states["final_rmse_mm"], 2))
  assert "closed_loop_final_rmse_mm" not in result
  # Which bounds the final plans run against, per bound and episode: one gradient step
  # of Adam at 0.01 from plans inside u_max leaves every command inside it.
  from dlom_jax.sim.env import COMMAND_BOUNDS
  active = result["solvers"]["adam:0.01"]["bounds_active_fraction"]
  assert list(active) == list(COMMAND_BOUNDS)
  assert all(len(v) == len(states["task"]) for v in active.values())
  assert all(f == 0.0 for b in ("u_max_x", "u_max_y", "u_max_theta") for f in active[b])
  # A plan at u_max all along, left where it is (a learning rate of 0), runs at u_max.
  states["actions"] = np.broadcast_to(np.asarray(test_cfg.sim.u_max, np.float32),
                                      states["actions"].shape).copy()
  save_states(tmp_path / "fast.npz", states, {"from": "task starts"})
  fast = headroom.write_headroom(test_cfg, tmp_path / "fast.npz", tmp_path / "fast",
                                 [("adam", 0.0)], 1)
  assert fast["solvers"]["adam:0"]["bounds_active_fraction"]["u_max_x"] == [1.0] * len(
      states["task"])
  # --loop from the starts: whole episodes of the MPC with the model as the plant. Its
  # first column is the start distance, and it runs the control steps asked for.
  loop = headroom.write_model_loop(test_cfg, tmp_path / "starts.npz", tmp_path / "loop",
                                   [("adam", 0.01)], 2)
  row = loop["solvers"]["adam:0.01"]
  every = row["median_rmse_mm_every_step"]
  assert len(every) == 3 and every[0] == pytest.approx(
      float(np.median(states["final_rmse_mm"])), abs=0.01)
  # Per episode, the RMSE after the last control step, and the best over all of them.
  assert np.median(row["last_rmse_mm"]) == pytest.approx(every[-1], abs=0.01)
  assert np.all(np.asarray(row["best_rmse_mm"]) <= np.minimum(row["last_rmse_mm"],
                                                               states["final_rmse_mm"]) + 0.01)
  # The best is over every step, not the start and the last alone.
  dip = headroom.summarise({"k": np.array([[3.0, 1.0, 2.0]])}, {
      "task": np.array([0]), "final_rmse_mm": np.array([3.0])}, test_cfg, "rmse_mm", True)
  assert dip["solvers"]["k"]["best_rmse_mm"] == [1.0]
  assert dip["solvers"]["k"]["last_rmse_mm"] == [2.0]
  # A horizon longer than the states' plans is refused, not cut to them and recorded whole.
  longer = dataclasses.replace(test_cfg, control=dataclasses.replace(
      test_cfg.control, steps_per_waypoint=states["actions"].shape[-2] + 1))
  with pytest.raises(ValueError, match=f"steps_per_waypoint={t + 1}: the states' plans hold "
                     f"{t} steps"):
    headroom.write_model_loop(longer, tmp_path / "starts.npz", tmp_path / "longer",
                              [("adam", 0.01)], 2)
  # A diverged rollout is named, not counted as a failure or written as NaN.
  curve = np.array([[3.0, 2.0], [3.0, np.nan]])
  with pytest.raises(ValueError, match=r"adam:0.01: rmse_mm is not finite in episodes \[1\] "
                     rf"\(tasks \[{states['task'][1]}\]\)"):
    headroom.summarise({"adam:0.01": curve}, states, test_cfg, "rmse_mm", from_starts=True)
  # A file that is not a Table I program's resume file is named as such.
  np.savez(tmp_path / "other.npz", steps=np.asarray(3))
  with pytest.raises(ValueError, match="other.npz: no done in it; not a resume file"):
    headroom.extract_stalled(tmp_path / "other.npz", tmp_path / "tasks.npz", test_cfg)
  with pytest.raises(ValueError, match="u_max is traced"):
    jax.jit(lambda u: model_loop(*untrained, states["history"][0], states["past_actions"][0],
                                 states["ee_pose"][0], states["actions"][0], states["goal"][0],
                                 2, 0.01, 1, u, 1, "adam"))(jnp.asarray(test_cfg.sim.u_max))


def test_closed_loop_runs_jitted_and_vmapped_over_tasks_and_hyperparameters(env, problem,
                                                                             test_cfg):
  from dlom_jax.control.closed_loop import Hyper, run_episode
  model, params, *_ = problem
  start = jax.jit(env.reset)()
  # Reachable targets: where a few known actions take the rod.
  moves = jnp.array([[-0.03, 0.02, 0.1], [0.02, -0.03, -0.1]])
  targets = jax.vmap(lambda u: jax.jit(env.rollout)(start, jnp.tile(u, (4, 1)))[0].keypoints)(
      moves)
  waypoints = jnp.stack([jnp.stack([(start.keypoints + t) / 2, t]) for t in targets])

  def episode(way, lr):
    hyper = Hyper(learning_rate=lr, grad_steps=jnp.asarray(2), steps_per_waypoint=jnp.asarray(2),
                  switch_tol=jnp.asarray(0.0), n_waypoints=jnp.asarray(2))
    return run_episode(env, model, params, start, way, hyper, n_steps=5, max_horizon=3,
                       max_grad_steps=2)

  # Tasks on one axis, learning rates on the other, one program.
  run = jax.jit(jax.vmap(jax.vmap(episode, in_axes=(None, 0)), in_axes=(0, None)))
  out = run(waypoints, jnp.array([0.1, 1.0]))
  assert out["rmse"].shape == (2, 2, 5) and out["actions"].shape == (2, 2, 5, 3)
  assert np.isfinite(np.asarray(out["rmse"])).all() and not np.asarray(out["unstable"]).any()
  assert (np.abs(np.asarray(out["actions"])) <= np.asarray(test_cfg.sim.u_max) + 1e-6).all()
  # With no tolerance to reach, a waypoint times out after its steps_per_waypoint steps,
  # and the last one is kept past its own timeout (at step 3), its horizon renewed.
  way = np.asarray(out["waypoint"])
  assert (way[..., :2] == 0).all() and (way[..., 2:] == 1).all(), way
  single = jax.jit(episode)(waypoints[1], jnp.asarray(1.0))
  np.testing.assert_allclose(np.asarray(single["rmse"]), np.asarray(out["rmse"][1, 1]), atol=1e-5)


def test_traced_waypoint_count_pads_with_the_target():
  w0, w1 = jnp.array([0.0, 0.0, 0.0]), jnp.array([4.0, -4.0, 2.0])
  way = jax.jit(lambda n: force_waypoints(w0, w1, n, max_waypoints=4))(jnp.asarray(2))
  np.testing.assert_allclose(np.asarray(way), [[2, -2, 1], [4, -4, 2], [4, -4, 2], [4, -4, 2]],
                             atol=1e-6)


@pytest.fixture(scope="module")
def controllers(problem, test_cfg):
  from dlom_jax.control import Models
  from dlom_jax.data.dataset import FieldStats
  from dlom_jax.models import representation
  model, params, *_ = problem
  k = test_cfg.sim.n_keypoints
  kp = FieldStats(np.zeros((k, 2), np.float32) + 0.1, np.ones((k, 2), np.float32) * 0.2)
  wr = FieldStats(np.zeros(3, np.float32), np.array([0.01, 0.01, 0.005], np.float32))
  nets = {}
  for name in ("p2ft", "f2pt"):
    m = representation.build(name, test_cfg.transformers, kp, wr)
    nets[name] = (m, m.init(jax.random.PRNGKey(1)))
  return Models(model, params, *nets["p2ft"], *nets["f2pt"])


@functools.lru_cache(maxsize=None)
def _task_targets(env):
  """The reset arc and the shapes that three known actions take it to. Computed once per
  environment: tracing MJX's rollout costs seconds even when XLA's cache holds its program."""
  start = jax.jit(env.reset)()
  moves = jnp.array([[-0.03, 0.02, 0.1], [0.02, -0.03, -0.1], [0.0, 0.04, 0.2]])
  return start, jax.jit(jax.vmap(
      lambda u: env.rollout(start, jnp.tile(u, (4, 1)))[0].keypoints))(moves)


@functools.lru_cache(maxsize=None)  # stacking MJX's many leaves eagerly takes a second
def _tasks(env, n):
  """Start at the reset arc; targets where known actions take the rod (the first n of 3)."""
  start, targets = _task_targets(env)
  return start, jax.tree_util.tree_map(lambda x: jnp.stack([x] * n), start), targets[:n]


def test_segmented_episodes_resume_to_the_same_result(env, controllers, test_cfg, tmp_path):
  from dlom_jax.control import episodes_program, run_episodes, stack_settings, strategy_setting
  cc = test_cfg.control
  settings = [strategy_setting("hybrid", cc), strategy_setting("p_mpc", cc)]
  hyper = stack_settings(settings)
  _, starts, targets = _tasks(env, 2)
  whole = episodes_program(env, controllers, settings, n_steps=cc.n_steps, segment_steps=3)
  ref, _ = run_episodes(whole, starts, targets, hyper)
  assert ref["rmse"].shape == (2, 2, cc.n_steps) and ref["waypoints"].shape[:3] == (2, 2, 2)
  assert (np.abs(ref["actions"]) <= np.asarray(test_cfg.sim.u_max) + 1e-6).all()
  # P-MPC's single waypoint is the target; hybrid's last one is too.
  np.testing.assert_allclose(ref["waypoints"][:, :, -1], np.stack([targets] * 2), atol=1e-6)

  resume = tmp_path / "episodes.resume.npz"

  def crash(msg):
    if msg.startswith("control steps 3/"):
      raise KeyboardInterrupt  # the run is cut off after its first segment was saved
  with pytest.raises(KeyboardInterrupt):
    run_episodes(whole, starts, targets, hyper, resume=resume, fingerprint="a", log=crash)
  assert resume.exists()
  with np.load(resume) as z:  # of the simulator's data, the integration state alone
    kept = {k for k in z.files if k.startswith("carry/plant.data.")}
  assert {"carry/plant.data.qpos", "carry/plant.data.qvel",
          "carry/plant.data.qacc_warmstart"} <= kept
  assert not {"carry/plant.data.xpos", "carry/plant.data.sensordata"} & kept
  assert not any("_impl" in k for k in kept)
  with np.load(resume) as z:  # each setting's own waypoint count, for extract_stalled
    np.testing.assert_array_equal(z["hyper/n_waypoints"], hyper.n_waypoints)
  with pytest.raises(ValueError, match="saved by a different run"):
    run_episodes(whole, starts, targets, hyper, resume=resume, fingerprint="b")
  lines = []
  out, seconds = run_episodes(whole, starts, targets, hyper, resume=resume, fingerprint="a",
                              log=lines.append)
  assert lines[0].startswith("resuming at control step 3")
  # The fields left out are recomputed before they are read: the same run, bit for bit.
  for key in ("rmse", "keypoints", "actions", "waypoint", "wrench", "predicted"):
    np.testing.assert_array_equal(out[key], ref[key], err_msg=key)
  assert whole.segment.cache_size() == 1  # the resumed carry did not compile it again
  segments = cc.n_steps // 3
  assert [len(s) for s in seconds] == [1, segments - 1]  # the cut-off run's, then this one's
  # Each invocation's devices are kept beside its times (here both ran on this CPU).
  from dlom_jax.control.strategies import resume_devices
  assert resume_devices(resume) == [f"1 x {jax.local_devices()[0].device_kind}"] * 2
  with np.load(resume) as z:  # a file from before the devices were kept
    np.savez(tmp_path / "old.npz", **{k: z[k] for k in z.files if k != "segment_devices"})
  assert resume_devices(tmp_path / "old.npz") == ["unknown"] * 2
  # A finished run is read back, with its times, rather than run again.
  def no_segment(msg):
    assert not msg.startswith("control steps"), msg
  again, seconds_again = run_episodes(whole, starts, targets, hyper, resume=resume,
                                      fingerprint="a", log=no_segment)
  assert seconds_again == seconds
  for key in ("rmse", "keypoints", "actions", "waypoint", "unstable", "waypoints"):
    np.testing.assert_array_equal(again[key], out[key], err_msg=key)
  # Keeping only some outputs keeps them alone, in memory and in the resume file.
  few = tmp_path / "few.resume.npz"
  kept, _ = run_episodes(whole, starts, targets, hyper, resume=few, fingerprint="a",
                         outputs=("rmse",))
  assert set(kept) == {"rmse", "unstable", "waypoints"}
  np.testing.assert_array_equal(kept["rmse"], ref["rmse"])
  with np.load(few) as z:
    assert [k for k in z.files if k.startswith("out/")] == ["out/rmse"]
  with pytest.raises(ValueError, match=r"saved without the outputs \['keypoints'\]"):
    run_episodes(whole, starts, targets, hyper, resume=few, fingerprint="a",
                 outputs=("rmse", "keypoints"))
  with pytest.raises(ValueError, match=r"outputs \['torque'\]: the loop returns only"):
    run_episodes(whole, starts, targets, hyper, outputs=("torque",))
  # Sharded over the two CPU devices, task by task, it is the same computation.
  sharded, _ = run_episodes(whole, starts, targets, hyper, devices=jax.devices())
  np.testing.assert_allclose(sharded["rmse"], ref["rmse"], atol=1e-6)
  # A batch of tasks equals the same tasks run one by one.
  single = run_task(env, controllers, cc, jax.tree_util.tree_map(lambda x: x[1], starts),
                    np.asarray(targets[1]), "p_mpc")
  np.testing.assert_allclose(single["rmse"], ref["rmse"][1, 1], atol=1e-5)


def test_single_task_entry_refuses_malformed_targets(env, controllers, test_cfg):
  from dlom_jax.control import TaskError
  start, _, targets = _tasks(env, 1)
  with pytest.raises(TaskError, match=r"expected \(5, 2\)"):
    run_task(env, controllers, test_cfg.control, start, np.zeros((11, 2)))
  with pytest.raises(TaskError, match="allows at most"):
    run_task(env, controllers, test_cfg.control, start, np.asarray(targets[0]) * 2)
  with pytest.raises(ValueError, match="strategy 'rl'"):
    run_task(env, controllers, test_cfg.control, start, np.asarray(targets[0]), "rl")


def test_policy_strategies_share_the_episode_outputs(env, test_cfg):
  from dlom_jax.control import run_policy_episode
  start, _, targets = _tasks(env, 1)
  k = test_cfg.sim.n_keypoints
  # A stand-in for a learned policy: push the tip toward the target's tip, too fast.
  def policy(obs):
    tip, goal = obs[2 * k - 2:2 * k], obs[4 * k - 2:4 * k]
    return jnp.concatenate([10.0 * (goal - tip), jnp.zeros(1)])
  out = jax.jit(lambda s, t: run_policy_episode(env, policy, s, t, n_steps=4))(start, targets[0])
  assert out["rmse"].shape == (4,) and out["keypoints"].shape == (4, k, 2)
  assert (np.abs(np.asarray(out["actions"])) <= np.asarray(test_cfg.sim.u_max) + 1e-6).all()
  assert float(out["rmse"][-1]) < float(jnp.sqrt(jnp.mean(jnp.sum(
      (start.keypoints - targets[0]) ** 2, -1))))


def test_a_horizon_longer_than_the_plan_buffer_is_refused(problem, env):
  from dlom_jax.control.closed_loop import Hyper, run_episode
  model, params, history, past, pose, target, u_max = problem
  actions = jnp.zeros((12, 3))
  with pytest.raises(ValueError, match="horizon 20: the action buffer holds 12"):
    optimise_actions(model, params, history, past, pose, actions, target, jnp.asarray([20])[0],
                     0.1, 1, u_max, max_steps=1)
  hyper = Hyper(learning_rate=jnp.asarray(0.1), grad_steps=jnp.asarray(1),
                steps_per_waypoint=jnp.asarray(5), switch_tol=jnp.asarray(0.03),
                n_waypoints=jnp.asarray(1))
  with pytest.raises(ValueError, match="the action buffer holds 3 steps"):
    run_episode(env, model, params, env.reset(), target[None], hyper, n_steps=2,
                max_horizon=3, max_grad_steps=1)


def test_zero_waypoints_are_refused():
  w0, w1 = jnp.zeros(3), jnp.ones(3)
  with pytest.raises(ValueError, match="n_waypoints=0: need at least one"):
    force_waypoints(w0, w1, 0)
  from dlom_jax.control import Setting
  with pytest.raises(ValueError, match="n_waypoints=0 must be >= 1"):
    Setting("x", 0.1, 2, 0, 50, 0.03, "sgd")


def test_dropping_infeasible_waypoints_keeps_the_path_and_the_target():
  from dlom_jax.control.planner import drop_infeasible
  shapes = jnp.arange(5.0)[:, None, None] * jnp.ones((5, 2, 2))
  ok = jnp.array([True, False, False, True, False])
  # Waypoints 1 and 2 become waypoint 3; the target (index 3 of 4 in use) stays, and so
  # do the paddings after it.
  got = np.asarray(drop_infeasible(shapes, ok, 4))[:, 0, 0]
  np.testing.assert_array_equal(got, [0, 3, 3, 3, 4])
  got = np.asarray(drop_infeasible(shapes, jnp.zeros(5, bool), 3))[:, 0, 0]
  np.testing.assert_array_equal(got, [2, 2, 2, 3, 4])


def test_run_task_refuses_a_batch_and_models_of_another_rod(env, controllers, test_cfg):
  from dlom_jax.control import Models
  start, starts, targets = _tasks(env, 2)
  with pytest.raises(ValueError, match="start holds a batch of states"):
    run_task(env, controllers, test_cfg.control, starts, np.asarray(targets[0]))
  model, params = controllers.dynamics, controllers.dynamics_params
  other = dataclasses.replace(model, n_keypoints=model.n_keypoints + 1)
  wrong = Models(other, params, controllers.p2ft, controllers.p2ft_params, controllers.f2pt,
                 controllers.f2pt_params)
  with pytest.raises(ValueError, match="dynamics model has 6 keypoints; .*sim.n_keypoints=5"):
    run_task(env, wrong, test_cfg.control, start, np.asarray(targets[0]))


def test_one_program_mixes_planners_and_optimizers(env, controllers, test_cfg):
  from dlom_jax.control import episodes_program, force_waypoints, run_episodes, stack_settings
  from dlom_jax.control.strategies import strategy_settings
  from dlom_jax.sim import statics
  cc = dataclasses.replace(test_cfg.control, strategies=("hybrid_exact", "hybrid_exact_linear",
                                                         "p_mpc_short"),
                           solvers=("sgd:0.5", "adam:0.01"))
  settings = strategy_settings(cc)
  assert [s.label for s in settings] == [
      "hybrid_exact", "hybrid_exact_linear", "p_mpc_short", "hybrid_exact@adam:0.01",
      "hybrid_exact_linear@adam:0.01", "p_mpc_short@adam:0.01"]
  assert [s.optimizer for s in settings] == ["sgd"] * 3 + ["adam"] * 3
  # A swept tension guard runs every setting again under it, labelled so.
  swept = strategy_settings(dataclasses.replace(cc, max_tension_sweep=(1.0, 2.5)))
  assert [s.label for s in swept[6:8]] == ["hybrid_exact@max_tension=1",
                                           "hybrid_exact_linear@max_tension=1"]
  assert swept[-1].label == "p_mpc_short@adam:0.01@max_tension=2.5"
  assert [s.max_tension for s in swept] == [0.0] * 6 + [1.0] * 6 + [2.5] * 6
  assert [dataclasses.replace(s, label="", max_tension=0.0) for s in swept[6:12]] == [
      dataclasses.replace(s, label="") for s in settings]
  np.testing.assert_array_equal(stack_settings(swept).max_tension, [0] * 6 + [1] * 6 + [2.5] * 6)
  # An unguarded setting keeps its fingerprint and merge key from before the guard was a
  # setting (committed resume files and solver-study points still match); a guarded one not.
  import types
  from dlom_jax.control import tasks as tasks_lib
  from dlom_jax.control.benchmark import _setting_key, episodes_fingerprint
  from dlom_jax.control.sweep import grid
  earlier = types.SimpleNamespace(**{k: v for k, v in vars(settings[0]).items()
                                     if k not in ("max_tension", "hold_tol", "fallback_horizon")})
  guarded = dataclasses.replace(settings[0], max_tension=1.0)
  holding = dataclasses.replace(settings[0], hold_tol=0.005)
  falling = dataclasses.replace(settings[0], fallback_horizon=cc.p_mpc_horizon)
  suite = types.SimpleNamespace(**{f: np.zeros(2) for f in tasks_lib.ARRAYS})
  fingerprint = lambda s: episodes_fingerprint([s], suite, test_cfg, controllers)
  assert fingerprint(settings[0]) == fingerprint(earlier) != fingerprint(guarded)
  assert fingerprint(holding) not in (fingerprint(settings[0]), fingerprint(guarded))
  assert fingerprint(falling) != fingerprint(settings[0])
  through = dataclasses.replace(test_cfg, control=dataclasses.replace(
      test_cfg.control, projection_gradient="straight_through"))
  assert episodes_fingerprint([settings[0]], suite, through, controllers) != fingerprint(
      settings[0])
  # A resumed run plans its waypoints again, so other planner models are another run.
  replanned = dataclasses.replace(controllers, f2pt_params=jax.tree_util.tree_map(
      lambda x: x + 1, controllers.f2pt_params))
  assert episodes_fingerprint([settings[0]], suite, test_cfg, replanned) != fingerprint(
      settings[0])
  key = lambda s: _setting_key(s.label, vars(s))
  assert key(settings[0]) == key(earlier) != key(guarded)
  assert key(holding) not in (key(settings[0]), key(guarded))
  assert key(falling) != key(settings[0])
  # The sweep's grid runs under the guard and the hold, and again under each swept guard.
  g = grid(dataclasses.replace(cc, max_tension=0.5, max_tension_sweep=(1.0,), hold_tol=0.004))
  assert [s.max_tension for s in g] == [0.5] * (len(g) // 2) + [1.0] * (len(g) // 2)
  assert {s.hold_tol for s in g} == {0.004}
  assert {s.hold_tol for s in strategy_settings(dataclasses.replace(cc, hold_tol=0.004))} == {
      0.004}
  assert g[len(g) // 2].label == g[0].label + " max_tension=1"
  start, starts, targets = _tasks(env, 2)
  # A seventh setting holds on the target with a band that every shape is in
  # (control.hold_tol): Hybrid moves towards its first waypoint, then stands still.
  held = dataclasses.replace(settings[0], label="held", hold_tol=1.0)
  program = episodes_program(env, controllers, settings + [held], n_steps=cc.n_steps,
                             segment_steps=3)
  # A Hyper with more waypoints than the program's plan holds would lose the target.
  too_many = stack_settings(settings + [held])
  too_many = too_many.replace(n_waypoints=too_many.n_waypoints + program.max_waypoints)
  with pytest.raises(ValueError, match=r"n_waypoints=\[\d.*exceeds the program's "
                     f"{program.max_waypoints}"):
    run_episodes(program, starts, targets, too_many)
  with pytest.raises(ValueError, match="holds 4 waypoints .* short of the target"):
    force_waypoints(jnp.zeros(3), jnp.ones(3), 5, max_waypoints=4)
  out, _ = run_episodes(program, starts, targets, stack_settings(settings + [held]))
  assert out["rmse"].shape == (7, 2, cc.n_steps) and np.isfinite(out["rmse"]).all()
  on_target = out["waypoint"][6] == held.n_waypoints - 1
  assert on_target.any() and not on_target.all()
  assert np.abs(out["actions"][6][~on_target]).max() > 1e-3
  np.testing.assert_array_equal(out["actions"][6][on_target], 0.0)
  # The exact planner's waypoints are the static map's equilibria at the interpolated
  # wrenches, from the start's wrench to the wrench that holds the target's shape.
  target_wrench = statics.wrench_from_keypoints(env.cfg, targets[0])
  forces = force_waypoints(start.wrench, target_wrench, cc.n_waypoints)
  expected = np.asarray(statics.keypoints_from_wrench(env.cfg, forces))
  np.testing.assert_allclose(out["waypoints"][1, 0, :cc.n_waypoints - 1], expected[:-1], atol=1e-5)
  np.testing.assert_allclose(out["waypoints"][1, 0, cc.n_waypoints - 1], np.asarray(targets[0]))
  # A setting in the mixed program is the same episode as that setting alone: the traced
  # optimizer index picks Adam's steps.
  alone = episodes_program(env, controllers, [settings[5]], n_steps=cc.n_steps, segment_steps=3)
  ref, _ = run_episodes(alone, starts, targets, stack_settings([settings[5]]))
  np.testing.assert_allclose(out["rmse"][5], ref["rmse"][0], atol=1e-5)
  assert not np.allclose(out["rmse"][2], out["rmse"][5])  # SGD and Adam differ


def test_the_mpc_brings_the_simulated_rod_to_its_target(env, controllers, test_cfg):
  """With the committed tiny EA-PE-GAT (pretrained/test), position-only MPC in the MJX
  simulator brings the rod from 66 mm to within a tenth of that of a reachable target, in
  20 control steps with Adam (measured: 0.5 mm; Levenberg-Marquardt 1.9 mm, left out here
  because its program takes minutes to compile on a CPU)."""
  from dlom_jax.control import episodes_program, run_episodes, stack_settings, strategy_setting
  from dlom_jax.control.closed_loop import shape_rmse
  root = Path(__file__).resolve().parent.parent / "pretrained" / "test" / "dynamics"
  model, params = dynamics.load_model(root / "ea_pe_gat")
  models = dataclasses.replace(controllers, dynamics=model, dynamics_params=params)
  start = jax.jit(env.reset)()
  target = jax.jit(env.rollout)(start, jnp.tile(jnp.array([0.0, 0.04, 0.2]), (8, 1)))[0].keypoints
  initial = float(shape_rmse(start.keypoints, target))
  assert initial > 0.05
  cc = dataclasses.replace(test_cfg.control, n_steps=20, steps_per_waypoint=10, grad_steps=3)
  settings = [strategy_setting("p_mpc_short", cc, "adam:0.01")]
  program = episodes_program(env, models, settings, n_steps=cc.n_steps)
  out, _ = run_episodes(program, jax.tree_util.tree_map(lambda x: x[None], start),
                        target[None], stack_settings(settings))
  final = out["rmse"][:, 0, -1]
  assert (final < 0.1 * initial).all(), (initial, final)
  assert not out["unstable"].any()


def _suite(env, n, cfg):
  """A TaskSuite of _tasks' starts and targets (no equilibrium search, no compile)."""
  from dlom_jax.control.tasks import TaskSuite
  start, starts, targets = _tasks(env, n)
  targets = np.asarray(targets)
  rmse = np.sqrt(np.mean(np.sum((targets - np.asarray(start.keypoints)) ** 2, -1), -1))
  return TaskSuite("paper", np.asarray(starts.data.qpos), np.asarray(starts.data.qvel),
                   np.asarray(starts.ee_pose), np.asarray(starts.keypoints),
                   np.asarray(starts.wrench), targets, np.zeros((n, 3), np.float32),
                   np.zeros((n, 3), np.float32), np.array([True] * n),
                   rmse.astype(np.float32))


def test_one_program_serves_a_grid_of_solvers_and_budgets(env, controllers, test_cfg, tmp_path,
                                                          monkeypatch):
  """The solver study runs each grid point through one compiled program with the point's
  solver and budget shared by every setting: Adam's point is the same episodes as its
  setting alone in a program of Adam only, and SGD's differs."""
  from dlom_jax.control import episodes_program, run_episodes, stack_settings, strategy_setting
  from dlom_jax.control import solver_study
  cfg = test_cfg
  suite = _suite(env, 2, cfg)
  out = solver_study.run_study(cfg, tmp_path, controllers, {"paper": suite})
  grid = cfg.control.study.grid
  assert [f"{r['solver']}@{r['budget']}" for r in out["runs"]] == list(grid)
  for run in out["runs"]:
    assert run["strategy"] == "p_mpc_short" and run["paper"]["large"]["n"] == 2
    assert run["ms_per_control_step_one_task"] > 0 and run["device"]
  assert (tmp_path / "mpc_solvers.png").exists() and (tmp_path / "config.json").exists()
  assert out["compiled_segment_programs"] == 1  # one program served every solver and budget
  # Each point matches its setting run alone, in a program of its own solver.
  cc = dataclasses.replace(cfg.control, grad_steps=2)
  alone = [strategy_setting("p_mpc_short", cc, "adam:0.01")]
  program = episodes_program(env, controllers, alone, n_steps=cc.n_steps,
                             segment_steps=cc.segment_steps)
  ref, _ = run_episodes(program, suite.start_states(env), jnp.asarray(suite.target_keypoints),
                        stack_settings(alone))
  adam, sgd = out["runs"][0]["paper"]["all"], out["runs"][1]["paper"]["all"]
  assert adam["final_rmse_mm_mean"] == pytest.approx(1e3 * ref["rmse"][0, :, -1].mean(),
                                                     abs=1e-3)
  assert sgd["final_rmse_mm_mean"] != pytest.approx(adam["final_rmse_mm_mean"], abs=1e-3)
  # A finished study reads its points back instead of running them again.
  monkeypatch.setattr(solver_study, "run_episodes", lambda *a, **k: pytest.fail("reran"))
  # So does its latency, also in an episodes' process, whose MJX compile flag it ignores.
  from dlom_jax.utils import mjx_xla_flags
  monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # restored afterwards
  mjx_xla_flags()
  assert "autotune" in os.environ["XLA_FLAGS"]
  monkeypatch.setattr(solver_study, "solve_latency", lambda *a, **k: pytest.fail("remeasured"))
  again = solver_study.run_study(cfg, tmp_path, controllers, {"paper": suite})
  assert again["runs"] == json.loads(json.dumps(out["runs"]))
  # A stopped run reports what it finished, running nothing, the rest listed as not run.
  (tmp_path / "points" / "sgd_0.5_b1.json").rename(tmp_path / "sgd.json")
  part = solver_study.run_study(cfg, tmp_path, controllers, {"paper": suite}, finished_only=True)
  assert part["runs"] == [r for r in again["runs"] if r["optimizer"] != "sgd"]
  assert part["finished_only"]
  assert part["skipped"][0]["why"] == "not run: the run stopped before this point"
  assert part["skipped"][0]["solver"] == "sgd:0.5"
  # As does a call told to run other points only.
  others = dataclasses.replace(cfg, control=dataclasses.replace(
      cfg.control, study=dataclasses.replace(cfg.control.study, run_points=(grid[0],))))
  other = solver_study.run_study(others, tmp_path, controllers, {"paper": suite})
  assert (other["runs"], other["skipped"]) == (part["runs"], part["skipped"])
  (tmp_path / "sgd.json").rename(tmp_path / "points" / "sgd_0.5_b1.json")
  with pytest.raises(FileNotFoundError, match="no latency measured"):
    solver_study.run_study(cfg, tmp_path / "empty", controllers, {"paper": suite},
                           finished_only=True)
  with pytest.raises(ValueError, match="'adam@2'"):
    solver_study.parse_point("adam@2")
  with pytest.raises(ValueError, match="'adam:1e-2@2' is 'adam:0.01@2' again"):
    solver_study.grid_points(("adam:0.01@2", "adam:1e-2@2"))
  # Another success definition is another result: the points run again.
  stricter = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, success_tol=0.001))
  with pytest.raises(pytest.fail.Exception, match="reran"):
    solver_study.run_study(stricter, tmp_path, controllers, {"paper": suite})
  # A solver's new revision runs its own points again, and only its own.
  from dlom_jax.control import mpc
  assert "momentum" not in [p.split(":")[0] for p in grid]
  monkeypatch.setitem(mpc.SOLVER_REVISIONS, "momentum", 2)
  kept = solver_study.run_study(cfg, tmp_path, controllers, {"paper": suite})
  assert kept["runs"] == again["runs"]

  def rerun(*args, resume=None, **kwargs):  # names the point that runs again
    raise RuntimeError(f"reran {resume.name}")
  monkeypatch.setattr(solver_study, "run_episodes", rerun)
  monkeypatch.setitem(mpc.SOLVER_REVISIONS, "sgd", 2)  # Adam's point, first, is read back
  with pytest.raises(RuntimeError, match=r"^reran sgd_0\.5_b1\.resume\.npz$"):
    solver_study.run_study(cfg, tmp_path, controllers, {"paper": suite})
  (tmp_path / "points" / "sgd_0.5_b1.json").write_text("{")
  with pytest.raises(ValueError, match="sgd_0.5_b1.json: unreadable"):
    solver_study.run_study(cfg, tmp_path, controllers, {"paper": suite})
  from dlom_jax.report import _solver_lines
  rows = [line for line in _solver_lines(again, "") if line.startswith("| mppi:0.3 | 1 |")]
  assert len(rows) == 1 and "p_mpc_short" in rows[0]
  assert rows[0].endswith(f" | {again['runs'][0]['device']} |")  # the card its episodes ran on
  text = "\n".join(_solver_lines(part, ""))
  assert "Written from a stopped run's finished points" in text
  assert "| sgd:0.5 | 1 | not run: the run stopped before this point |" in text


def test_a_path_the_exact_map_finds_infeasible_falls_back_to_position_only_mpc(
    env, controllers, test_cfg):
  """From the reset arc, a target bent the other way puts the linear force path's midpoint
  near the straight rod, whose grasped end lies outside the workspace; a target bent the
  same way does not. ``hybrid_static_fallback`` runs p_mpc's episode on the first, its
  long horizon renewed when it runs out, and ``hybrid_static``'s on the second, in one
  program. The static pair here is the exact map (the test has no trained one)."""
  from dlom_jax.control import episodes_program, run_episodes, stack_settings, strategy_setting
  from dlom_jax.control.benchmark import path_fallbacks
  from dlom_jax.control.strategies import RepresentationPair
  from dlom_jax.sim.statics import ExactRepresentation
  # Two of p_mpc's horizons per episode, so that the second one starts inside it.
  cc = dataclasses.replace(test_cfg.control, n_steps=2 * test_cfg.control.p_mpc_horizon)
  models = dataclasses.replace(controllers, static=RepresentationPair(
      ExactRepresentation("exact_p2ft", env.cfg), None,
      ExactRepresentation("exact_f2pt", env.cfg), None))
  start = jax.jit(env.reset)()
  targets = jnp.stack([jax.jit(lambda b=b: env.reset(bend=b))().keypoints for b in (1.2, -1.5)])
  starts = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), start)
  fallback = strategy_setting("hybrid_static_fallback", cc)
  plain = strategy_setting("hybrid_static", cc)
  assert fallback.plan_buffer == fallback.fallback_horizon == cc.p_mpc_horizon
  assert cc.p_mpc_horizon > cc.steps_per_waypoint
  assert dataclasses.replace(fallback, label=plain.label, fallback_horizon=0) == plain
  settings = [fallback, plain, strategy_setting("p_mpc", cc)]
  program = episodes_program(env, models, settings, n_steps=cc.n_steps)
  out, _ = run_episodes(program, starts, targets, stack_settings(settings))
  last = cc.n_waypoints - 1
  np.testing.assert_array_equal(path_fallbacks(out["waypoint"][0], fallback), [False, True])
  np.testing.assert_array_equal(out["waypoint"][0, 1], last)  # on the target throughout
  np.testing.assert_array_equal(out["waypoints"][0, 1],
                                np.broadcast_to(np.asarray(targets[1]),
                                                out["waypoints"][0, 1].shape))
  for k in ("actions", "rmse"):
    np.testing.assert_allclose(out[k][0, 0], out[k][1, 0], atol=1e-6)  # its own path
    np.testing.assert_allclose(out[k][0, 1], out[k][2, 1], atol=1e-6)  # p_mpc's episode
  assert np.abs(out["actions"][1, 1] - out["actions"][2, 1]).max() > 1e-3  # the two differ
  with pytest.raises(ValueError, match="fallback_horizon=0 where the program's setting "
                                       "'hybrid_static_fallback' has 6"):
    program.hyper([plain, plain, settings[2]])
  with pytest.raises(ValueError, match="fallback_horizon=-1 must be >= 0"):
    dataclasses.replace(plain, fallback_horizon=-1)


def test_a_program_refuses_settings_its_static_sizes_cannot_hold(env, controllers, test_cfg):
  from dlom_jax.control import episodes_program, stack_settings, strategy_setting
  cc = test_cfg.control
  short = strategy_setting("p_mpc_short", cc, "adam:0.01")
  program = episodes_program(env, controllers, [short], n_steps=cc.n_steps,
                             optimizers=("adam", "mppi"), max_grad_steps=4)
  assert program.optimizers == ("adam", "mppi") and program.max_grad_steps == 4
  mppi = dataclasses.replace(short, optimizer="mppi", grad_steps=4)
  hyper = program.hyper([mppi], shared_solver=True)
  assert int(hyper.optimizer) == 1 and int(hyper.grad_steps) == 4 and hyper.optimizer.ndim == 0
  with pytest.raises(ValueError, match="grad_steps=5 exceeds the program's 4"):
    program.hyper([dataclasses.replace(short, grad_steps=5)])
  with pytest.raises(ValueError,
                     match="optimizer 'levenberg_marquardt' is not one of the program's"):
    program.hyper([dataclasses.replace(short, optimizer="levenberg_marquardt")])
  with pytest.raises(ValueError, match="n_waypoints=3 exceeds the program's 1"):
    program.hyper([dataclasses.replace(short, n_waypoints=3)])
  with pytest.raises(ValueError, match="planner 'exact'"):
    program.hyper([strategy_setting("hybrid_exact", cc, "adam:0.01")])
  with pytest.raises(ValueError, match="2 settings for a program of 1"):
    program.hyper([short, short])
  with pytest.raises(ValueError, match="share one optimizer and grad_steps"):
    stack_settings([short, mppi], ("adam", "mppi"), shared_solver=True)


def test_the_handover_history_is_the_policys_last_steps(test_cfg):
  from dlom_jax.control.handover import handover_history, handover_setting
  start = np.full((1, 2, 2), 0.5)
  shapes = np.arange(1, 5, dtype=float)[None, :, None, None] * np.ones((1, 4, 2, 2))
  actions = np.arange(1, 5, dtype=float)[None, :, None] * np.ones((1, 4, 3))
  h, past = handover_history(start, shapes, actions, 3)  # the current shape last
  assert h[0, :, 0, 0].tolist() == [2, 3, 4] and past[0, :, 0].tolist() == [3, 4]
  # Fewer policy steps than the history: the rod was at rest in its start shape before.
  h, past = handover_history(start, shapes[:, :1], actions[:, :1], 3)
  assert h[0, :, 0, 0].tolist() == [0.5, 0.5, 1] and past[0, :, 0].tolist() == [0, 1]
  with pytest.raises(ValueError, match=r"actions \(1, 3, 3\): expected"):
    handover_history(start, shapes, actions[:, :3], 3)
  # P-MPC plans over what is left of the episode after the policy (3 of 6 steps).
  cc = test_cfg.control
  cfg = dataclasses.replace(test_cfg, control=dataclasses.replace(
      cc, handover=dataclasses.replace(cc.handover, strategy="p_mpc")))
  assert handover_setting(cfg).steps_per_waypoint == 3 < cc.p_mpc_horizon


def test_a_policy_hands_the_rod_over_to_the_mpc_in_motion(env, controllers, test_cfg):
  """control.handover: after the policy's steps the MPC goes on from the rod's last state,
  its dynamics model reading the policy's last shapes and commands (a rod in motion)."""
  from dlom_jax.control import run_episodes, stack_settings, strategy_setting
  from dlom_jax.control.handover import handover_episodes, handover_programs
  cc = test_cfg.control
  # The mixed-planner test's single Adam program: its compile is cached.
  setting = strategy_setting("p_mpc_short", cc, "adam:0.01")
  _, starts, targets = _tasks(env, 2)
  k = test_cfg.sim.n_keypoints

  def policy(obs):  # a stand-in for a learned policy: the tip toward the target's tip
    tip, goal = obs[2 * k - 2:2 * k], obs[4 * k - 2:4 * k]
    return jnp.concatenate([10.0 * (goal - tip), jnp.zeros(1)])
  with pytest.raises(ValueError, match="steps=6: need 1 <= steps < control.n_steps=6"):
    handover_programs(env, controllers, setting, policy, test_cfg, steps=6)
  run = handover_programs(env, controllers, setting, policy, test_cfg, steps=3)
  out, _ = handover_episodes(run, starts, targets)
  assert out["rmse"].shape == (2, cc.n_steps) and not out["unstable"].any()
  final, first = run.policy_steps(starts, targets)
  np.testing.assert_array_equal(out["keypoints"][:, :3], np.asarray(first["keypoints"]))
  assert np.abs(np.asarray(first["keypoints"][:, -1] - starts.keypoints)).max() > 1e-3
  rest = dataclasses.replace(run.program, n_steps=cc.n_steps - 3)
  h = controllers.dynamics.history
  moving, _ = run_episodes(rest, final, targets, stack_settings([setting]),
                           history=np.asarray(first["keypoints"])[:, -h:],
                           past_actions=np.asarray(first["actions"])[:, -(h - 1):])
  np.testing.assert_allclose(out["rmse"][:, 3:], moving["rmse"][0], atol=1e-6)
  np.testing.assert_allclose(out["actions"][:, 3:], moving["actions"][0], atol=1e-6)
  # The same state read as a rod at rest is another plan: the history reaches the model.
  at_rest, _ = run_episodes(rest, final, targets, stack_settings([setting]))
  assert np.abs(at_rest["actions"][0] - moving["actions"][0]).max() > 1e-4
  # The past commands reach the loop's carry (EA-PE-GAT itself reads only the newest).
  carry, _ = rest.init(final, targets, stack_settings([setting]),
                       history=np.asarray(first["keypoints"])[:, -h:],
                       past_actions=np.asarray(first["actions"])[:, -(h - 1):])
  np.testing.assert_array_equal(np.asarray(carry.past_actions[0]),
                                np.asarray(first["actions"])[:, -(h - 1):])
  np.testing.assert_array_equal(np.asarray(carry.history[0]),
                                np.asarray(first["keypoints"])[:, -h:])
  with pytest.raises(ValueError, match="resume without a fingerprint"):
    handover_episodes(run, starts, targets, resume=Path("unused.npz"))
  # A plan that needs more steps than the policy leaves is refused.
  with pytest.raises(ValueError, match=r"take 6 control steps, more than the 3 left"):
    handover_programs(env, controllers, strategy_setting("p_mpc", cc), policy, test_cfg, 3)
  with pytest.raises(ValueError, match=r"history of shape \(2, 2, 5, 2\): expected"):
    run_episodes(rest, final, targets, stack_settings([setting]),
                 history=np.asarray(first["keypoints"])[:, -2:],
                 past_actions=np.asarray(first["actions"])[:, -(h - 1):])


def test_a_resumed_handover_must_match_the_policy_and_what_it_reads(test_cfg, tmp_path):
  """The handover's saved MPC part follows where the policy left the rod, so its
  fingerprint names the policy's checkpoint, its steps and its observation."""
  import dataclasses
  from dlom_jax.control.handover import handover_fingerprint
  ckpt = tmp_path / "000000000001"
  ckpt.mkdir()
  (ckpt / "params").write_bytes(b"one")
  ppo = test_cfg.ppo
  first = handover_fingerprint("base", 3, ckpt, ppo)
  assert handover_fingerprint("base", 3, ckpt, ppo) == first
  others = [handover_fingerprint("other", 3, ckpt, ppo),
            handover_fingerprint("base", 4, ckpt, ppo),
            handover_fingerprint("base", 3, ckpt,
                                 dataclasses.replace(ppo, known_clamped_keypoint=True)),
            handover_fingerprint("base", 3, ckpt, dataclasses.replace(ppo, include_wrench=False))]
  (ckpt / "params").write_bytes(b"two")
  others.append(handover_fingerprint("base", 3, ckpt, ppo))
  assert len({first, *others}) == 6


def test_the_report_shows_each_headroom_and_model_loop_run(test_cfg, tmp_path):
  from dlom_jax.report import report
  prov = {"command": "python -m experiments.plan_headroom", "commit": "abcdef0",
          "device": {"devices": ["cpu"]}, "date": "2026-12-18"}
  common = {"provenance": prov, "states": "runs/starts.npz", "episodes": 4, "horizon": 200,
            "success_tol_mm": 10.0}
  plan = {**common, "solvers": {"adam:0.01": {
      "median_plan_rmse_mm": {"0": 266.0, "100": 4.91}, "episodes_below_success_tol":
      {"0": 0, "100": 3}}}}
  loop = {**common, "control_steps": 60, "grad_steps": 2, "solvers": {"sgd:0.1": {
      "median_rmse_mm": {"0": 261.5, "1": 257.0, "60": 146.3}, "episodes_below_success_tol":
      {"0": 0, "1": 0, "60": 1}}}}
  (tmp_path / "plan_headroom_a" / "exact").mkdir(parents=True)
  (tmp_path / "plan_headroom_a" / "exact" / "plan_headroom.json").write_text(json.dumps(plan))
  (tmp_path / "model_loop.json").write_text(json.dumps(loop))
  (tmp_path / "model_loop_notes.json").write_text(json.dumps({"note": "not a run"}))
  text = report(test_cfg, tmp_path).split("## How far the solver takes a plan (ours)")[1]
  assert "### `model_loop_notes.json`\n\nNot a plan_headroom run's file" in text
  first, second = text.split("### `plan_headroom_a/exact/plan_headroom.json`")[1].split(
      "### `model_loop.json`")
  assert "Gradient steps on one control step's plan" in first and "(4 episodes, horizon 200)" \
      in first
  assert "| adam:0.01 | 266 / 4.91 | 3 of 4 |" in first
  assert "60 control steps of the MPC, 2 gradient steps each" in second
  assert "| solver | median (mm) at step 0 / 1 / 60 | below 10 mm at step 60 |" in second
  assert "| sgd:0.1 | 262 / 257 / 146 | 1 of 4 |" in second


def test_the_report_shows_each_handover_run(test_cfg, tmp_path):
  from dlom_jax.report import report
  large = {"n": 8, "success_rate": 0.875, "held_success_rate": 0.75,
           "final_rmse_mm_median": 2.5}
  run = {"provenance": {"command": "python -m experiments.handover", "commit": "abcdef0",
                        "device": {"devices": ["cpu"]}, "date": "2026-12-16"},
         "handover": {"steps": 100, "strategy": "p_mpc_short", "solver": "adam:0.01"},
         "hold_tol": 0.005, "n_steps": 200, "suites": {"paper": {"n_tasks": 8}},
         "rows": [{"strategy": "rl>p_mpc_short", "paper": {"large": large}},
                  {"strategy": "rl", "paper": {"large": {**large, "success_rate": 0.75}}}]}
  (tmp_path / "handover_cpu").mkdir()
  (tmp_path / "handover_cpu" / "handover.json").write_text(json.dumps(run))
  text = report(test_cfg, tmp_path).split("### Policy first, MPC to finish: `handover_cpu`")[1]
  assert "first 100 of 200 control steps, then p_mpc_short (adam:0.01) finishes, holding on " \
         "the target below 5 mm." in text
  assert "| rl>p_mpc_short | paper | 8 | 87.5% | 75.0% | 2.5 |" in text
  assert "| rl | paper | 8 | 75.0% | 75.0% | 2.5 |" in text


def test_the_report_lists_each_missing_stage_and_names_a_corrupt_file(test_cfg, tmp_path):
  from dlom_jax.report import report
  prov = {"command": "python -m experiments.ppo", "commit": "abcdef0",
          "device": {"devices": ["cpu"]}, "date": "2026-12-18"}
  (tmp_path / "ppo.json").write_text(json.dumps({"provenance": prov,
                                                 "training": {"env_steps": 1000}}))
  text = report(test_cfg, tmp_path)
  assert "Policy trained for 1,000 environment steps" in text
  missing = text.split("No result file was found for: ")[1].split(". Run")[0]
  assert missing == ("data (collect), transformers, dynamics models (prediction), "
                     "shape control (Table I), MPC sweep")
  (tmp_path / "shape_control_notes").mkdir()
  (tmp_path / "shape_control_notes" / "shape_control.json").write_text(json.dumps({"a": 1}))
  assert ("### Shape control, another run: `shape_control_notes/`\n\nNot a "
          "shape_control.json: it holds no 'settings', 'suites' and 'table': left out."
          in report(test_cfg, tmp_path))
  # A stage's main file of another kind is named, not a KeyError deep in its table.
  for name, kind in (("shape_control.json", "a shape_control.json"),
                     ("mpc_solvers.json", "an mpc_solvers.json"),
                     ("robustness.json", "a robustness.json"),
                     ("handover.json", "a handover.json")):
    (tmp_path / name).write_text(json.dumps({"provenance": prov}))
    with pytest.raises(ValueError, match=f"{name}: not {kind}"):
      report(test_cfg, tmp_path)
    (tmp_path / name).unlink()
  (tmp_path / "ppo.json").write_text(json.dumps({"training": {}}))
  with pytest.raises(ValueError, match="ppo.json: not a ppo.json"):
    report(test_cfg, tmp_path)
  (tmp_path / "transformers.json").write_text("{not json")
  with pytest.raises(ValueError, match="transformers.json: cannot read it as JSON"):
    report(test_cfg, tmp_path)
