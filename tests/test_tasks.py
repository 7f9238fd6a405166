"""The shape-control task suites, target validation and the metrics."""

import dataclasses

import numpy as np
import pytest

from dlom_jax.config import apply_overrides, get_preset
from dlom_jax.control import metrics
from dlom_jax.config import ConfigError
from dlom_jax.control.tasks import (TaskError, check_target, draw_equilibria, load_suites,
                                    make_suites, save_suites, select_suites, travel_steps)


@pytest.fixture(scope="module")
def suites(env, test_cfg):
  return make_suites(env, test_cfg)


def test_suites_are_deterministic_and_classed_by_their_bounds(env, test_cfg, suites):
  tc = test_cfg.control.tasks
  paper, ext = suites["paper"], suites["extended"]
  assert (int(paper.large.sum()), int((~paper.large).sum())) == (tc.n_large, tc.n_small)
  assert len(ext) == tc.n_extended
  for s in (paper, ext):
    rmse = np.sqrt(np.mean(np.sum((s.start_keypoints - s.target_keypoints) ** 2, -1), -1))
    np.testing.assert_allclose(rmse, s.initial_rmse, rtol=1e-5)
    assert (rmse[s.large] >= tc.large_min_rmse).all()
    assert ((rmse[~s.large] >= tc.small_min_rmse) & (rmse[~s.large] <= tc.small_max_rmse)).all()
    for target in s.target_keypoints:  # every target is a valid shape of this rod
      check_target(test_cfg.sim, target)
  # No task of the paper suite reappears in the extended one.
  pairs = lambda s: {(a.tobytes(), b.tobytes()) for a, b in zip(s.start_qpos, s.target_keypoints)}
  assert not pairs(paper) & pairs(ext)
  again = make_suites(env, test_cfg)["paper"]
  np.testing.assert_array_equal(again.target_keypoints, paper.target_keypoints)
  np.testing.assert_array_equal(again.start_qpos, paper.start_qpos)


def test_travel_steps_bound_every_task(env, test_cfg, suites):
  sim = test_cfg.sim  # u_max * dt: 5 mm, 5 mm and 0.02 rad per control step
  assert travel_steps([0, 0, 0], [0.05, -0.02, 0.1], sim) == 10
  assert travel_steps([0.1, 0, 0.2], [0.1, 0, -0.1], sim) == 15  # the angle is not wrapped
  np.testing.assert_array_equal(travel_steps(np.zeros((2, 3)), [[0.0051, 0, 0], [0, 0, 0]], sim),
                                [2, 0])
  from dlom_jax.sim.env import WorkspaceError
  with pytest.raises(WorkspaceError, match=r"target_pose \[nan, 0.0, 0.0\]: not finite"):
    travel_steps([0, 0, 0], [np.nan, 0, 0], sim)  # not -2**63 steps, a feasible task
  with pytest.raises(WorkspaceError, match=r"start_pose of shape \(2,\): expected"):
    travel_steps([0, 0], [0, 0, 0], sim)
  # The test preset draws no limit; 220 steps drops the two pairs beyond it (256 and 310).
  unlimited = np.concatenate([travel_steps(s.start_ee_pose, s.target_ee_pose, sim)
                              for s in suites.values()])
  assert unlimited.max() > 220
  cfg = apply_overrides(test_cfg, ["--control.n_steps=300",
                                   "--control.tasks.max_travel_steps=220"]).validate()
  for s in make_suites(env, cfg).values():
    assert (travel_steps(s.start_ee_pose, s.target_ee_pose, sim) <= 220).all()
  tight = apply_overrides(cfg, ["--control.tasks.max_travel_steps=150"]).validate()
  with pytest.raises(TaskError, match="max_travel_steps"):
    make_suites(env, tight)
  with pytest.raises(ConfigError, match="max_travel_steps=400"):
    apply_overrides(cfg, ["--control.tasks.max_travel_steps=400"]).validate()


def test_start_states_rebuild_the_equilibria(env, jit_step, suites):
  import jax
  starts = suites["paper"].start_states(env)
  first = jax.tree_util.tree_map(lambda x: x[0], starts)
  held = jit_step(first, np.zeros(3, np.float32))  # at equilibrium: holding still keeps it
  np.testing.assert_allclose(np.asarray(held.keypoints), suites["paper"].start_keypoints[0],
                             atol=2e-3)
  assert not bool(held.unstable)


def test_the_exact_pool_is_the_simulators_equilibria(env, jit_step, test_cfg):
  """control.tasks.source=exact: the static map's continuation finds the equilibria that
  settling the simulator along the same paths finds, or reports the path as not ok."""
  exact_cfg = apply_overrides(test_cfg, ["--control.tasks.source=exact"]).validate()
  pool = test_cfg.control.tasks.pool
  settled = draw_equilibria(env, test_cfg, 0, pool)
  exact = draw_equilibria(env, exact_cfg, 0, pool)
  both = settled["ok"] & exact["ok"]
  # Paths that cross a fold: the simulated rod snaps to another branch, the continuation
  # reports them. (On the test preset's 4 capsules about half of them do.)
  assert both.sum() >= 4, (settled["ok"], exact["ok"])
  np.testing.assert_allclose(exact["ee_pose"], settled["ee_pose"], atol=1e-4)  # the same poses
  gap = np.linalg.norm(exact["keypoints"] - settled["keypoints"], axis=-1).max(-1)
  assert gap[both].max() < 1e-3, gap[both]  # m
  np.testing.assert_allclose(exact["qpos"][both], settled["qpos"][both], atol=5e-3)
  np.testing.assert_allclose(exact["wrench"][both], settled["wrench"][both], atol=2e-3)
  assert not exact["qvel"].any()
  # In the simulator an exact state is at rest: holding still keeps its shape.
  i = int(np.argmax(exact["ok"]))
  state = env.state_from(*(exact[f][i] for f in ("qpos", "qvel", "ee_pose", "keypoints",
                                                 "wrench")))
  with pytest.raises(ValueError, match=rf"qpos of shape \(2,\): this rod's state has "
                                       rf"\({env.model.nq},\)"):
    env.state_from(exact["qpos"][i][:2], *(exact[f][i] for f in ("qvel", "ee_pose",
                                                               "keypoints", "wrench")))
  held = state
  for _ in range(3):
    held = jit_step(held, np.zeros(3, np.float32))
  np.testing.assert_allclose(np.asarray(held.keypoints), exact["keypoints"][i], atol=1e-3)
  assert not bool(held.unstable)


def test_suites_round_trip_and_refuse_other_configs(tmp_path, test_cfg, suites):
  path = tmp_path / "tasks.npz"
  save_suites(path, suites, test_cfg)
  loaded = load_suites(path, test_cfg)
  np.testing.assert_array_equal(loaded["extended"].start_qvel, suites["extended"].start_qvel)
  picked = select_suites(loaded, ("extended", "paper"))  # control.suites' order, not the file's
  assert list(picked) == ["extended", "paper"]
  assert list(select_suites(loaded, ("paper",))) == ["paper"]
  with pytest.raises(TaskError, match="no extended suite"):
    select_suites({"paper": loaded["paper"]}, ("paper", "extended"))
  for other, field in ((["--control.tasks.seed=1"], "tasks.seed"),
                       (["--control.tasks.source=exact"], "tasks.source")):
    with pytest.raises(TaskError, match=f"different tasks config .first difference, file vs "
                                        f"ours: {field}: "):
      load_suites(path, apply_overrides(test_cfg, other))
  # A file written before a tasks field existed holds its default: the same draw.
  import json
  with np.load(path) as z:
    arrays = {k: z[k] for k in z.files}
  meta = json.loads(bytes(arrays["meta"]).decode())
  del meta["tasks"]["source"]
  arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
  older = tmp_path / "older.npz"
  np.savez(older, **arrays)
  np.testing.assert_array_equal(load_suites(older, test_cfg)["paper"].start_qpos,
                                suites["paper"].start_qpos)
  # Arrays missing, of the wrong shape, of disagreeing lengths or not finite are named.
  k = test_cfg.sim.n_keypoints
  n = len(suites["paper"])
  target = arrays["paper/target_keypoints"]
  for change, needle in (
      (lambda a: a.pop("paper/target_keypoints"), r"'paper' lacks the arrays \['target_keyp"),
      (lambda a: a.update({"paper/target_keypoints": target[:, :-1]}),
       rf"paper/target_keypoints has shape \({n}, {k - 1}, 2\), expected \({n}, {k}, 2\)"),
      (lambda a: a.update({"paper/large": arrays["paper/large"][:-1]}),
       "'paper''s arrays disagree on the number of tasks"),
      (lambda a: a.update({"paper/target_keypoints": np.where(
          np.arange(n)[:, None, None] == 1, np.nan, target)}),
       r"paper/target_keypoints is not finite in tasks \[1\]")):
    bad = dict(arrays)
    change(bad)
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(TaskError, match=needle):
      load_suites(tmp_path / "bad.npz", test_cfg)
  path.write_bytes(b"not a task file")
  with pytest.raises(TaskError, match="not a readable task file"):
    load_suites(path, test_cfg)
  with pytest.raises(TaskError, match="no such task file"):  # a typo is not a new draw
    load_suites(tmp_path / "taks.npz", test_cfg)
  assert not (tmp_path / "taks.npz").exists()


def test_malformed_or_infeasible_targets_are_refused():
  sim = get_preset("paper").sim
  k = sim.n_keypoints
  line = np.stack([np.linspace(0, sim.length, k), np.zeros(k)], -1)
  radius = sim.length / (np.pi / 2)  # a quarter circle: a shape of this rod
  s = np.linspace(0, sim.length, k) / radius
  check_target(sim, radius * np.stack([np.sin(s), 1 - np.cos(s)], -1))
  with pytest.raises(TaskError, match=r"unreachable: its grasped end \[1.0, 0.0\] lies 1.0000 m"
                                      r" from the clamp, beyond the workspace radius 0.9500 m"):
    check_target(sim, line)  # fully stretched
  # Three straight segments, then turns of 70 degrees: a loop that crosses the rod's start.
  heading = np.concatenate([np.zeros(3), np.cumsum(np.full(k - 4, np.radians(70)))])
  step = sim.length / (k - 1) * np.stack([np.cos(heading), np.sin(heading)], -1)
  with pytest.raises(TaskError, match="crosses itself"):
    check_target(sim, np.concatenate([np.zeros((1, 2)), np.cumsum(step, 0)]))
  with pytest.raises(TaskError, match=r"shape \(7, 2\): expected \(11, 2\)"):
    check_target(sim, line[:7])
  bad = line.copy()
  bad[3, 1] = np.nan
  with pytest.raises(TaskError, match=r"non-finite values at keypoints \[3\]"):
    check_target(sim, bad)
  with pytest.raises(TaskError, match="not at the clamp"):
    check_target(sim, line + 0.1)
  with pytest.raises(TaskError, match="allows at most"):
    check_target(sim, line * 1.5)  # a rod 1.5 m long
  with pytest.raises(TaskError, match="would need it to shrink"):
    check_target(sim, line * 0.5)


def test_metrics_on_hand_made_episodes():
  sim, cc = get_preset("paper").sim, get_preset("paper").control
  t, k = 6, sim.n_keypoints
  rmse = np.array([[0.3, 0.1, 0.02, 0.008, 0.005, 0.004],   # succeeds at step 4
                   [0.3, 0.2, 0.009, 0.02, 0.03, 0.03]])    # dips below, ends above
  start = np.zeros((k, 2))
  kp = np.zeros((2, t, k, 2))
  kp[1, 3:, -1] = [0.3, 0.0]  # task 1: the tip jumps 0.3 m in one step under a small action
  actions = np.full((2, t, 3), 0.01)
  m = metrics.episode_metrics(rmse, kp, actions, start, sim, cc)
  np.testing.assert_array_equal(m["success"], [True, False])
  np.testing.assert_allclose(m["final_rmse_mm"], [4.0, 30.0])
  # Task 1 passed through the band at step 3 but failed: it has no step to success.
  np.testing.assert_array_equal(m["steps_to_success"], [4, np.nan])
  np.testing.assert_array_equal(m["abrupt_steps"], [0, 1])
  summary = metrics.summarise(m, np.array([True, False]))
  assert summary["large"]["success_rate"] == 1.0 and summary["small"]["success_rate"] == 0.0
  assert summary["all"]["steps_to_success_median"] == 4.0
  assert summary["small"]["steps_to_success_median"] is None
  assert summary["all"]["abrupt_episodes"] == 1
  # Held: below the threshold at each of the last success_hold_steps steps. Episode 0 is
  # below for its last 3; one that ends below after leaving the band is not held.
  ends_back = np.array([[0.3, 0.1, 0.02, 0.008, 0.005, 0.004],
                        [0.3, 0.009, 0.008, 0.02, 0.03, 0.009]])
  for hold, held in ((3, [True, False]), (4, [False, False]), (1, [True, True])):
    c = dataclasses.replace(cc, success_hold_steps=hold)
    m2 = metrics.episode_metrics(ends_back, kp, actions, start, sim, c)
    np.testing.assert_array_equal(m2["held_success"], held)
    np.testing.assert_array_equal(m2["success"], [True, True])
  assert metrics.summarise(m2, np.array([True, True]))["all"]["held_success_rate"] == 1.0
  m3 = metrics.episode_metrics(rmse, kp, actions, start, sim,
                               dataclasses.replace(cc, success_hold_steps=3))
  assert metrics.summarise(m3, np.array([True, True]))["all"]["held_success_rate"] == 0.5
  # An unstable episode is a failure whatever its RMSE says, and stays out of the means.
  m = metrics.episode_metrics(rmse, kp, actions, start, sim, cc, np.array([True, False]))
  np.testing.assert_array_equal(m["success"], [False, False])
  summary = metrics.summarise(m, np.array([True, True]))
  assert summary["all"]["unstable_episodes"] == 1 and summary["all"]["final_rmse_mm_mean"] == 30.0
  # The peak clamp force: the largest |[Fx, Fy]| of the episode (Mz is no force); an
  # unstable episode's is left out.
  wrench = np.zeros((2, t, 3))
  wrench[0, 2] = [0.3, -0.4, 5.0]
  wrench[1, 4] = [0.0, 0.2, 0.0]
  m = metrics.episode_metrics(rmse, kp, actions, start, sim, cc, wrench=wrench)
  np.testing.assert_allclose(m["peak_clamp_force_n"], [0.5, 0.2])
  summary = metrics.summarise(m, np.array([True, True]))["all"]
  assert (summary["peak_clamp_force_n_median"], summary["peak_clamp_force_n_max"]) == (
      pytest.approx(0.35), pytest.approx(0.5))
  m = metrics.episode_metrics(rmse, kp, actions, start, sim, cc, np.array([True, False]),
                              wrench=wrench)
  assert metrics.summarise(m, np.array([True, True]))["all"]["peak_clamp_force_n_max"] == \
      pytest.approx(0.2)
  # The plans' own predicted error: K keypoints each 3 mm off the goal is an RMSE of 3 mm,
  # averaged over the episode's last tenth (here its last step).
  predicted = np.full((2, t), k * 0.003 ** 2)
  predicted[1, -1] = k * 0.03 ** 2  # the second's last plan falls 30 mm short
  m = metrics.episode_metrics(rmse, kp, actions, start, sim, cc, predicted=predicted)
  np.testing.assert_allclose(m["plan_rmse_mm"], [3.0, 30.0])
  summary = metrics.summarise(m, np.array([True, False]))
  assert summary["small"]["failed_plan_rmse_mm_median"] == pytest.approx(30.0)
  assert summary["small"]["failed_final_rmse_mm_median"] == pytest.approx(30.0)
  assert summary["small"]["failed_episodes"] == 1
  assert "failed_plan_rmse_mm_median" not in summary["large"]  # nothing failed there
  # An unstable episode has no final RMSE: it fails but is not among the diagnosed ones.
  m = metrics.episode_metrics(rmse, kp, actions, start, sim, cc, np.array([True, False]),
                              predicted=predicted)
  summary = metrics.summarise(m, np.array([True, True]))
  assert summary["all"]["success_rate"] == 0.0 and summary["all"]["failed_episodes"] == 1
  lo, hi = metrics.wilson_interval(8, 10)
  assert abs(lo - 0.490) < 2e-3 and abs(hi - 0.943) < 2e-3  # the textbook values
