"""The MJX rod against C MuJoCo, physics invariants, batching and bad input."""

import dataclasses
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlom_jax.config import ConfigError, SimConfig
from dlom_jax.sim import (DLOEnv, SimulationError, WorkspaceError,
                          raise_if_unstable, reference, workspace_radius)

# MJX runs in float32, C MuJoCo in float64; over 10 control steps (100 physics steps)
# the keypoints agree to ~1e-5 m and the wrench to ~1% of its largest force or moment.
KEYPOINT_TOL_M = 5e-5
WRENCH_RTOL = 2e-2
# Capsule ends are rigid-body points on hinges, so lengths hold to float32 precision.
SEGMENT_LENGTH_TOL_M = 1e-5


def random_actions(cfg: SimConfig, key, shape):
  """Velocities within 60% of u_max (the 4-capsule rod reaches less than a fine one)."""
  return 0.6 * jax.random.uniform(key, shape + (3,), minval=-1, maxval=1) * jnp.asarray(cfg.u_max)


def test_mjx_matches_c_mujoco(env, jit_reset, jit_rollout):
  cfg = env.cfg
  s0 = jit_reset()
  drift = np.array([-0.6, 0.3, 0.6]) * np.asarray(cfg.u_max)  # inward, up, turning
  actions = drift + 0.5 * np.asarray(random_actions(cfg, jax.random.PRNGKey(0), (10,)), np.float64)
  _, traj = jit_rollout(s0, jnp.asarray(actions, jnp.float32))

  controls = reference.servo_controls(cfg, actions[None])
  state0 = reference.initial_state(env.mj_model, np.asarray(s0.data.qpos)[None])
  states, _ = reference.rollout(env.mj_model, state0, controls, nthread=1)
  n = cfg.n_substeps
  ends, wrench_c = reference.observe(env.mj_model, states[0, n - 1::n], controls[0, n - 1::n])
  lo, hi, frac = (env._kp_lo, env._kp_hi, env._kp_frac)
  keypoints_c = (1 - frac) * ends[:, lo] + frac * ends[:, hi]

  np.testing.assert_allclose(np.asarray(traj.keypoints), keypoints_c, atol=KEYPOINT_TOL_M, rtol=0)
  # Forces are compared on the scale of the largest force, the moment on its own.
  force_scale = np.abs(wrench_c[:, :2]).max()
  moment_scale = np.abs(wrench_c[:, 2]).max()
  tol = WRENCH_RTOL * np.array([force_scale, force_scale, moment_scale])
  error = np.abs(np.asarray(traj.wrench) - wrench_c).max(axis=0)
  assert (error <= tol).all(), (error, tol)
  # The motion was not trivial: the tip moved by centimetres and the wrench changed.
  assert np.abs(keypoints_c[-1, -1] - np.asarray(s0.keypoints)[-1]).max() > 0.01
  assert not bool(traj.unstable.any())


def test_segment_lengths_preserved(env, jit_reset, jit_rollout):
  s0 = jit_reset()
  final, _ = jit_rollout(s0, random_actions(env.cfg, jax.random.PRNGKey(1), (10,)))
  ends = np.asarray(env.capsule_ends(final.data))
  lengths = np.linalg.norm(np.diff(ends, axis=0), axis=-1)
  np.testing.assert_allclose(lengths, env.cfg.segment_length, atol=SEGMENT_LENGTH_TOL_M)
  # Keypoints are both rod ends and evenly spaced in arc length.
  np.testing.assert_allclose(np.asarray(final.keypoints[0]), 0.0, atol=1e-6)
  np.testing.assert_allclose(np.asarray(final.keypoints[-1]), ends[-1], atol=1e-6)


def test_reset_arc_is_an_equilibrium(env, jit_reset, jit_step):
  from dlom_jax.sim import statics
  s0 = jit_reset()
  # Held still, the rod stays put, and the simulator's sensor reads the wrench that reset
  # gives in closed form (0.17% in Mz and 1.2e-5 N of force measured on this rod).
  settled, _ = env.settle(s0, 30)
  assert np.abs(np.asarray(settled.keypoints - s0.keypoints)).max() < 1e-5
  np.testing.assert_allclose(float(settled.wrench[2]), float(s0.wrench[2]), rtol=5e-3)
  assert np.abs(np.asarray(settled.wrench[:2])).max() < 3e-5
  # And the arc is the equilibrium that wrench holds, by the static recursion.
  np.testing.assert_allclose(np.asarray(statics.keypoints_from_wrench(env.cfg, s0.wrench)),
                             np.asarray(s0.keypoints), atol=1e-6)
  # Without the forward pass the state steps identically.
  lazy = jax.jit(lambda: env.reset(forward=False))()
  np.testing.assert_array_equal(np.asarray(lazy.keypoints), np.asarray(s0.keypoints))
  u = jnp.array([0.03, -0.02, 0.1])
  np.testing.assert_array_equal(np.asarray(jit_step(lazy, u).keypoints),
                                np.asarray(jit_step(s0, u).keypoints))


@pytest.fixture(scope="module")
def settled(env):
  pose = np.array([0.45, 0.55, 2.2])
  return pose, env.equilibrium(pose)


def test_wrench_consistent_with_static_equilibrium(env, settled):
  pose, state = settled
  cfg = env.cfg
  np.testing.assert_allclose(np.asarray(state.ee_pose), pose, atol=1e-5)
  fx, fy, mz = np.asarray(state.wrench, np.float64)
  ends = np.asarray(env.capsule_ends(state.data), np.float64)[:-1]  # hinge i sits at ends[i]
  bending_moment = cfg.bending_stiffness * np.asarray(state.data.qpos[:cfg.n_capsules], np.float64)
  # Cut the rod at hinge i: the clamp's wrench, carried to x_i, is the bending moment there.
  predicted = -mz + ends[:, 0] * fy - ends[:, 1] * fx
  scale = np.abs(bending_moment).max()
  assert scale > 1e-4  # the rod really is bent
  np.testing.assert_allclose(predicted, bending_moment, atol=0.02 * scale)
  # And it is at rest.
  assert np.abs(np.asarray(state.data.qvel)).max() < 1e-3


def test_the_static_map_reproduces_a_settled_state(env, settled):
  from dlom_jax.sim import statics
  _, state = settled
  fitted = statics.wrench_from_keypoints(env.cfg, state.keypoints)
  np.testing.assert_allclose(np.asarray(fitted), np.asarray(state.wrench), atol=1e-5)
  # The hinge angles are the elastica of the keypoints' own wrench, to float rounding.
  n = env.cfg.n_capsules
  headings = np.cumsum(np.asarray(state.data.qpos[:n]))
  np.testing.assert_allclose(np.asarray(statics.static_chain(env.cfg, fitted).headings),
                             headings, atol=1e-5)
  # The sensor's wrench gives the shape to a fraction of a millimetre, not exactly: on the
  # test preset's four 25 cm capsules the settled rod keeps a steady joint acceleration
  # (qacc up to 4e-4 rad/s^2, unchanged by 30 solver iterations or 300 more settling
  # steps) and the sensor reads 0.2-0.3% off the keypoints' own wrench: 0.37 mm at the tip and
  # 1.1 mrad of heading. The 0.1 mm tolerance holds on the paper rod's 220 settled states
  # (tests/test_statics.py).
  exact = statics.static_chain(env.cfg, state.wrench)
  assert np.abs(np.asarray(exact.keypoints - state.keypoints)).max() < 1e-3
  np.testing.assert_allclose(np.asarray(exact.ee_pose), np.asarray(state.ee_pose), atol=3e-3)


def test_equilibrium_is_reproducible_and_batched(env, settled):
  pose, state = settled
  again = env.equilibrium(pose)
  np.testing.assert_array_equal(np.asarray(again.keypoints), np.asarray(state.keypoints))
  batch = env.equilibrium(np.stack([pose, pose]))
  # Batched and single programs are compiled separately: equal up to float rounding.
  for i in range(2):
    np.testing.assert_allclose(np.asarray(batch.keypoints[i]), np.asarray(state.keypoints),
                               atol=1e-6)


def test_the_batched_equilibrium_program_follows_a_replaced_model(test_cfg, monkeypatch):
  """``equilibria`` keys its compiled program on the env's model, as the eager reset does:
  an env whose model was replaced (another stiffness) must not reuse the old program."""
  from dlom_jax.sim import env as env_lib
  keys = []

  def fake(env, model_id, n_steps):
    keys.append((model_id, n_steps))
    return lambda poses: (SimpleNamespace(unstable=np.zeros(len(poses), bool)),
                          np.ones(len(poses), bool))
  monkeypatch.setattr(env_lib, "_equilibrium_fn", fake)
  env = DLOEnv(test_cfg.sim)
  pose = np.asarray(env_lib.arc_tip_pose(test_cfg.sim, 1.2))
  env.equilibria(pose[None], settle_steps=1)
  env.model = env.with_params(stiffness=2 * test_cfg.sim.bending_stiffness)
  env.equilibria(pose[None], settle_steps=1)
  assert keys[0][1] == keys[1][1] and keys[0][0] != keys[1][0] == id(env.model)
  with pytest.raises(WorkspaceError, match=r"ee_poses of shape \(0, 3\): no pose"):
    env.equilibria(np.zeros((0, 3)))


def test_a_jitted_step_compiles_once_for_the_reset_state_and_its_own_outputs(env, jit_step):
  """env.reset() places its state as the step places its outputs, so a step loop from
  it compiles once (with some leaves uncommitted it compiled twice). The session's step
  is reused: it may already hold the loop's one program, never a second for it."""
  u = jnp.array([0.01, 0.0, 0.0])
  state = env.reset()
  assert all(x.committed for x in jax.tree_util.tree_leaves(state))
  n = jit_step._cache_size()
  jit_step(jit_step(state, u), u)
  assert jit_step._cache_size() <= n + 1


def test_an_eager_reset_is_the_jitted_one_and_one_program_serves_every_model(env, jit_reset):
  """An eager reset runs as one compiled program: the same state as ``jax.jit(env.reset)``
  (op by op, MJX's forward pass rounded differently and compiled each op on its own),
  one program for every given model, and an env that still pickles."""
  import pickle
  for x, y in zip(jax.tree_util.tree_leaves(env.reset()), jax.tree_util.tree_leaves(jit_reset())):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  soft, stiff = (env.reset(env.with_params(stiffness=k), bend=1.0) for k in (0.01, 0.02))
  given = [k for k in env._reset_programs if not k[1]]  # the programs of a given model
  assert len(given) == 1 and env._reset_programs[given[0]]._cache_size() == 1
  # At rest the arc's wrench is the pure moment -k * bend / n of each model's stiffness.
  np.testing.assert_allclose(np.asarray([soft.wrench[2], stiff.wrench[2]]),
                             -np.array([0.01, 0.02]) / env.cfg.n_capsules, rtol=1e-5)
  assert pickle.loads(pickle.dumps(env))._reset_programs == {}


def test_vmapped_batch_equals_loop(env, jit_reset, jit_rollout, batched_rollout):
  b, t = 3, 4
  actions = random_actions(env.cfg, jax.random.PRNGKey(2), (b, t))
  s0 = jit_reset()
  batch0 = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), s0)
  final_b, traj_b = batched_rollout(batch0, actions)
  for i in range(b):
    final_i, traj_i = jit_rollout(s0, actions[i])
    np.testing.assert_allclose(np.asarray(traj_b.keypoints[i]), np.asarray(traj_i.keypoints),
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(traj_b.wrench[i]), np.asarray(traj_i.wrench),
                               atol=1e-6, rtol=1e-4)


def test_same_seed_same_result(env, jit_reset, jit_rollout):
  s0 = jit_reset()
  runs = [jit_rollout(s0, random_actions(env.cfg, jax.random.PRNGKey(seed), (5,)))[1]
          for seed in (7, 7, 8)]
  np.testing.assert_array_equal(np.asarray(runs[0].keypoints), np.asarray(runs[1].keypoints))
  np.testing.assert_array_equal(np.asarray(runs[0].wrench), np.asarray(runs[1].wrench))
  assert not np.array_equal(np.asarray(runs[0].keypoints), np.asarray(runs[2].keypoints))


def test_vmap_over_physical_parameters(env, jit_reset):
  stiffness = jnp.array([0.5, 1.0, 2.0]) * env.cfg.bending_stiffness
  damping = jnp.array([0.02, 0.05, 0.05])
  s0 = jit_reset()
  u = jnp.array([-0.03, 0.02, 0.1])
  step_b = jax.jit(jax.vmap(
      lambda k, c: env.step(s0, u, env.with_params(stiffness=k, damping=c)), in_axes=(0, 0)))
  out = step_b(stiffness, damping)
  step_one = jax.jit(env.step)
  for i in range(3):
    one = step_one(s0, u, env.with_params(stiffness=stiffness[i], damping=damping[i]))
    np.testing.assert_allclose(np.asarray(out.wrench[i]), np.asarray(one.wrench), rtol=1e-4,
                               atol=1e-7)
  # The parameters took effect: each rod answers the same motion differently.
  wrench = np.asarray(out.wrench)
  assert np.abs(wrench[1] - wrench[2]).max() > 1e-5 and np.abs(wrench[0] - wrench[1]).max() > 1e-5


def test_actions_are_clipped(env, jit_reset, jit_step):
  s0 = jit_reset()
  s1 = jit_step(s0, jnp.array([1.0, -1.0, 5.0]))
  np.testing.assert_allclose(np.asarray(s1.applied_u), [0.05, -0.05, 0.2], atol=1e-5)
  np.testing.assert_allclose(np.asarray(s1.ee_pose - s0.ee_pose),
                             np.array([0.05, -0.05, 0.2]) * env.cfg.control_dt, atol=1e-6)


def test_step_projects_commands_onto_workspace(env, jit_reset, jit_step):
  r = workspace_radius(env.cfg)
  projected, moved = env.project_pose(jnp.array([0.0, 2.0, 5.0]))
  np.testing.assert_allclose(np.asarray(projected), [0.0, r, env.cfg.max_ee_angle], atol=1e-6)
  assert bool(moved)
  inside, moved = env.project_pose(jnp.array([0.3, 0.4, 1.0]))
  np.testing.assert_allclose(np.asarray(inside), [0.3, 0.4, 1.0], atol=1e-7)
  assert not bool(moved)
  # A command from the workspace boundary outward is projected back inside it.
  s0 = jit_reset()
  at_edge = s0.replace(ee_pose=jnp.array([0.0, r, np.pi / 2]))
  s1 = jit_step(at_edge, jnp.array([0.0, 0.05, 0.0]))
  assert bool(s1.ee_clipped)
  assert float(jnp.linalg.norm(s1.ee_pose[:2])) <= r + 1e-5
  assert abs(float(s1.applied_u[1])) < 1e-4
  assert not bool(jit_step(s0, jnp.array([-0.05, 0.0, 0.0])).ee_clipped)


@pytest.mark.parametrize("field,value,needle", [
    ("n_capsules", 1, "at least 2 capsules"),
    ("n_keypoints", 6, "at most one per capsule end"),
    ("young_modulus", 0.0, "non-positive stiffness"),
    ("young_modulus", -1e7, "non-positive stiffness"),
    ("timestep", 0.03, "whole multiple"),
    ("integrator", "verlet", "choose euler"),
    ("length", float("inf"), "must be finite"),
    # The reset arc must be a pose the gripper may hold: a flat arc reaches past the rim.
    ("reset_bend", 0.2, "beyond the workspace radius"),
    ("reset_bend", 4.0, "exceeds sim.max_ee_angle"),
])
def test_impossible_configs_rejected(test_cfg, field, value, needle):
  cfg = dataclasses.replace(test_cfg.sim, **{field: value})
  with pytest.raises(ConfigError, match=needle) as info:
    DLOEnv(cfg)
  assert f"sim.{field}={value!r}" in str(info.value)


@pytest.mark.parametrize("pose,needle", [
    ([1.2, 0.0, 0.0], "unreachable"),
    ([0.3, 0.2, 4.0], "max_ee_angle"),
    ([0.3, 0.2], "expected"),
    ([np.nan, 0.2, 0.0], "not finite"),
])
def test_bad_poses_rejected(env, pose, needle):
  with pytest.raises(WorkspaceError, match=needle) as info:
    env.equilibrium(pose)
  if len(pose) == 3 and np.isfinite(pose).all():
    assert str(pose[0]) in str(info.value)


def test_bad_actions_rejected(env, jit_reset):
  s0 = jit_reset()
  with pytest.raises(ValueError, match=r"shape \(2,\)"):
    env.step(s0, jnp.zeros(2))
  with pytest.raises(ValueError, match="dtype int32"):
    env.step(s0, jnp.zeros(3, jnp.int32))
  # A NaN would poison the state and an inf would be clipped to u_max without a word.
  for bad in (jnp.nan, jnp.inf):
    with pytest.raises(ValueError, match=r"action u=\[.*, 0.0, 0.0\]: not finite"):
      env.step(s0, jnp.array([bad, 0.0, 0.0]))
  with pytest.raises(ValueError, match="bend=nan: expected one finite angle"):
    env.reset(bend=jnp.nan)
  with pytest.raises(ValueError, match="stiffness=-1.0: the hinge stiffness must be finite and "
                                       "positive"):
    env.with_params(stiffness=-1.0)
  with pytest.raises(ValueError, match="settle_steps=-3: need a whole number"):
    env.equilibria(np.asarray(s0.ee_pose)[None], settle_steps=-3)


def test_nan_is_detected_not_passed_on(env, jit_reset, jit_step):
  s0 = jit_reset()
  with pytest.raises(ValueError, match="damping=nan: the hinge damping must be finite"):
    env.with_params(damping=jnp.nan)  # refused where it is concrete
  n = env.cfg.n_capsules
  broken = env.model.replace(dof_damping=env.model.dof_damping.at[:n].set(jnp.nan))
  s1 = jit_step(s0, jnp.array([0.01, 0.0, 0.0]), broken)
  assert bool(s1.unstable)
  with pytest.raises(SimulationError, match="became unstable"):
    raise_if_unstable(s1)
  raise_if_unstable(jit_step(s0, jnp.array([0.01, 0.0, 0.0])))  # a healthy step passes


def test_commands_at_the_rim_stay_within_u_max_and_the_workspace(env, jit_step, jit_reset):
  """Near the workspace's rim a plain radial projection asked up to 1.18 x u_max on one axis
  (this test's draw); the step keeps every axis within u_max and the pose on the disc, and
  goes to the reachable pose nearest the commanded one."""
  from dlom_jax.sim.env import project_command
  cfg, ws = env.cfg, env.workspace
  r, u_max, dt = ws.radius, np.asarray(cfg.u_max), cfg.control_dt
  rng = np.random.default_rng(0)
  n = 2000
  phi = rng.uniform(-np.pi, np.pi, n)
  rad = r - rng.uniform(0.0, 0.01, n)
  pose = np.stack([rad * np.cos(phi), rad * np.sin(phi), rng.uniform(-2, 2, n)], -1)
  u = rng.uniform(-1.5, 1.5, (n, 3)) * u_max
  nxt, applied, moved = jax.jit(jax.vmap(lambda p, v: project_command(ws, p, v)))(
      jnp.asarray(pose, jnp.float32), jnp.asarray(u, jnp.float32))
  nxt, applied = np.asarray(nxt, np.float64), np.asarray(applied, np.float64)
  assert (np.abs(applied) <= u_max * (1 + 1e-5)).all(), np.abs(applied / u_max).max(0)
  assert (np.linalg.norm(nxt[:, :2], axis=-1) <= r + 1e-6).all()
  assert np.asarray(moved).any() and not np.asarray(moved).all()
  # Nearest: no point of the feasible set (disc within one step's box) on a fine grid is
  # closer to where the clipped command would go.
  want = pose[:, :2] + np.clip(u, -u_max, u_max)[:, :2] * dt
  box = u_max[:2] * dt
  gx, gy = np.meshgrid(np.linspace(-1, 1, 201), np.linspace(-1, 1, 201))
  grid = np.stack([gx.ravel(), gy.ravel()], -1) * box
  for i in range(0, n, 50):
    pts = pose[i, :2] + grid
    pts = pts[np.linalg.norm(pts, axis=-1) <= r]
    best = np.linalg.norm(pts - want[i], axis=-1).min()
    assert np.linalg.norm(nxt[i, :2] - want[i]) <= best + box.max() / 100, i
  # Through the environment's step: tangential and outward at the rim, both at u_max.
  s0 = jit_reset()
  at = s0.replace(ee_pose=jnp.array([r * np.cos(0.7), r * np.sin(0.7), 0.0]))
  s1 = jit_step(at, jnp.array([0.05, 0.05, 0.0]))
  assert bool(s1.ee_clipped)
  assert (np.abs(np.asarray(s1.applied_u)) <= u_max * (1 + 1e-5)).all(), s1.applied_u
  assert float(jnp.linalg.norm(s1.ee_pose[:2])) <= r + 1e-6


def test_command_bounds_name_the_bound_each_step_of_a_plan_runs_against():
  """The diagnosis of a stalled plan: each bound is reported where it acts and only there,
  along the poses the plan reaches one after another."""
  from dlom_jax.sim.env import COMMAND_BOUNDS, Workspace, command_bounds
  ws = Workspace(u_max=(0.05, 0.05, 0.5), control_dt=0.1, radius=0.3, max_angle=1.0)
  step = 0.05 * 0.1
  cases = {  # pose, actions (T, 3), the bounds acting at each step
      "interior": ((0.0, 0.0, 0.0), [(0.005, -0.005, 0.05)], [()]),
      "rim": ((0.3 - step / 4, 0.0, 0.0), [(0.05, 0.0, 0.0)], [("disc", "u_max_x")]),
      "theta": ((0.0, 0.0, 1.0), [(0.0, 0.0, 0.2)], [("theta_limit",)]),
      "fast_y": ((0.0, 0.0, 0.0), [(0.0, -0.1, 0.0)], [("u_max_y",)]),
      # The second step starts where the first ended, half a step from the rim.
      "to_rim": ((0.3 - 1.5 * step, 0.0, 0.0), [(0.05, 0.0, 0.0)] * 2,
                 [("u_max_x",), ("disc", "u_max_x")]),
  }
  for name, (pose, actions, expected) in cases.items():
    active = np.asarray(command_bounds(ws, jnp.asarray(pose, jnp.float32),
                                       jnp.asarray(actions, jnp.float32)))
    want = np.array([[b in row for b in COMMAND_BOUNDS] for row in expected])
    np.testing.assert_array_equal(active, want, err_msg=name)


def test_actions_that_are_not_arrays_are_refused(env, jit_reset):
  s0 = jit_reset()
  with pytest.raises(TypeError, match=r"action u=\[0.01, 0.0, 0.0\] is a list"):
    env.step(s0, [0.01, 0.0, 0.0])


def test_the_saved_integration_state_is_mujocos_for_every_field_mjx_keeps():
  """INTEGRATION_FIELDS, the fields a resume file keeps, are MuJoCo's own definition of
  the integration state (each elementary flag of mjSTATE_INTEGRATION), mapped to mjx.Data
  fields: a field left out (the warm start, say, which a bit-for-bit resume on the test
  preset does not notice) or a state MJX gains later fails here."""
  import mujoco
  from mujoco import mjx

  from dlom_jax.sim import INTEGRATION_FIELDS
  integration = int(mujoco.mjtState.mjSTATE_INTEGRATION)
  data_fields = {f.name for f in dataclasses.fields(mjx.Data)}
  expected, absent = set(), set()
  for name in dir(mujoco.mjtState):
    bit = int(getattr(mujoco.mjtState, name)) if name.startswith("mjSTATE_") else 0
    if not bit or bit & (bit - 1) or not bit & integration:
      continue  # not one elementary flag of the integration state
    state = name.removeprefix("mjSTATE_").lower()
    field = next((f for f in (state, f"{state}_state", f"qacc_{state}") if f in data_fields),
                 None)
    if field:
      expected.add(field)
    else:
      absent.add(state)
  assert "qacc_warmstart" in expected and absent <= {"plastic"}, absent  # MJX has no plastic state
  assert set(INTEGRATION_FIELDS) == expected
