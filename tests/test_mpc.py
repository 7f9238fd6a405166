"""The MPC's solvers (dlom_jax.control.mpc) on problems whose optimum is known."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlom_jax.config.schema import OPTIMIZER_NAMES
from dlom_jax.control import mpc

U_MAX = jnp.array([0.05, 0.05, 0.2])


@dataclasses.dataclass(frozen=True)
class LinearModel:
  """X_t = X_0 + (u_1 + ... + u_t) B: a rollout linear in the actions, so the shape error
  is a convex quadratic in them whose minimisers are known."""

  b: np.ndarray  # (3, 2K)
  history: int = 1

  def rollout(self, params, keypoints, past_actions, ee_pose, actions, remat=True):
    moves = jnp.cumsum(actions @ jnp.asarray(self.b), axis=0)
    return keypoints[-1] + moves.reshape(actions.shape[0], -1, 2)


# Two keypoints; each action component moves one coordinate (and u_z a second one).
MODEL = LinearModel(np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0],
                              [0.0, 0.0, 0.5, 0.25]]))
START = jnp.zeros((1, 2, 2))
T, H = 8, 5  # buffer and horizon


def _target(total):
  """The shape after actions that sum to ``total`` (3,) over the horizon."""
  return (jnp.asarray(total) @ jnp.asarray(MODEL.b)).reshape(2, 2)


def _solve(name, value, steps, target, actions=None, state=None, horizon=H):
  actions = jnp.zeros((T, 3)) if actions is None else actions
  return jax.jit(lambda a, s: mpc.solve_actions(
      MODEL, None, START, jnp.zeros((0, 3)), jnp.zeros(3), a, target, jnp.asarray(horizon),
      jnp.asarray(value), jnp.asarray(steps), U_MAX, 50, name, state=s))(actions, state)


def _error(actions, target):
  return float(mpc.shape_error(MODEL, None, START, jnp.zeros((0, 3)), jnp.zeros(3), actions,
                               target, jnp.asarray(H)))


def test_the_config_and_the_mpc_know_the_same_solvers():
  assert OPTIMIZER_NAMES == mpc.OPTIMIZERS


@pytest.mark.parametrize("name,value,steps,tol", [
    ("sgd", 0.05, 50, 1e-6), ("adam", 0.003, 50, 1e-2), ("adam_carried", 0.003, 50, 1e-2),
    ("momentum", 0.05, 50, 1e-2), ("momentum_carried", 0.05, 50, 1e-2),
    ("levenberg_marquardt", 1e-6, 2, 1e-10),
    ("mppi", 0.2, 50, 1e-2)])
def test_each_solver_reaches_a_known_optimum_inside_the_bounds(name, value, steps, tol):
  target = _target([0.1, -0.08, 0.3])  # inside the horizon's reach: the optimum is 0
  before = _error(jnp.zeros((T, 3)), target)
  actions, _, _ = _solve(name, value, steps, target)
  assert _error(actions, target) < tol * before, name
  assert (np.abs(np.asarray(actions)) <= np.asarray(U_MAX) + 1e-7).all()
  # Past the horizon nothing reaches the cost, and no solver moves those actions.
  np.testing.assert_array_equal(np.asarray(actions[H:]), 0.0)


def test_momentum_is_the_heavy_ball_on_sgd():
  """Its first step is SGD's; its second adds 0.9 of the first step's gradient."""
  target = _target([0.1, -0.08, 0.3])
  sgd1, mom1 = (np.asarray(_solve(n, 0.05, 1, target)[0]) for n in ("sgd", "momentum"))
  np.testing.assert_allclose(mom1, sgd1, rtol=1e-6, atol=1e-9)
  sgd2 = np.asarray(_solve("sgd", 0.05, 2, target)[0])
  mom2 = np.asarray(_solve("momentum", 0.05, 2, target)[0])
  # SGD's second step is sgd2 - sgd1; momentum's is that plus 0.9 times the first (sgd1).
  np.testing.assert_allclose(mom2, sgd2 + 0.9 * sgd1, rtol=1e-5, atol=1e-9)


def test_levenberg_marquardt_solves_a_linear_least_squares_in_one_step():
  target = _target([0.1, -0.08, 0.3])
  one, state, _ = _solve("levenberg_marquardt", 1e-6, 1, target)
  assert _error(one, target) < 1e-10 * _error(jnp.zeros((T, 3)), target)
  # The step is the minimum-norm one: spread evenly over the horizon's steps.
  np.testing.assert_allclose(np.asarray(one[:H]), np.tile([0.02, -0.016, 0.06], (H, 1)),
                             atol=1e-6)
  # A kept step shrinks the damping, but never below its starting value.
  assert float(state[0]) == 1.0
  _, shrunk, _ = _solve("levenberg_marquardt", 1e-6, 1, target, state=(jnp.asarray(4.0),))
  assert float(shrunk[0]) == pytest.approx(4 / 3)


def test_levenberg_marquardt_ends_on_the_bound_of_an_unreachable_target():
  # Twice the horizon's reach in x: the constrained optimum saturates u_x at every step.
  target = _target([2 * H * 0.05, 0.0, 0.0])
  actions, _, _ = _solve("levenberg_marquardt", 1e-6, 3, target)
  np.testing.assert_allclose(np.asarray(actions[:H, 0]), 0.05, rtol=1e-6)
  np.testing.assert_allclose(np.asarray(actions[:H, 1:]), 0.0, atol=1e-7)


def test_carried_state_builds_up_across_control_steps_and_shifts_with_the_plan():
  target = _target([0.1, -0.08, 0.3])
  actions, state, _ = _solve("adam_carried", 0.01, 3, target)
  adam = state[0][0]
  assert int(adam.count) == 3
  shifted = mpc.next_solver_state("adam_carried", state, actions, jnp.asarray(False))
  np.testing.assert_array_equal(np.asarray(shifted[0][0].mu[:-1]), np.asarray(adam.mu[1:]))
  np.testing.assert_array_equal(np.asarray(shifted[0][0].mu[-1]), 0.0)
  _, again, _ = _solve("adam_carried", 0.01, 3, target, mpc.warm_start(actions), shifted)
  assert int(again[0][0].count) == 6  # the moments went on, not from zero
  # The restarting Adam of the committed runs ignores the state it is given.
  _, restarted, _ = _solve("adam", 0.01, 3, target, mpc.warm_start(actions), shifted)
  assert int(restarted[0][0].count) == 3
  # A new waypoint starts the state again; MPPI's key runs on.
  fresh = mpc.next_solver_state("adam_carried", state, actions, jnp.asarray(True))
  assert int(fresh[0][0].count) == 0 and not np.asarray(fresh[0][0].mu).any()
  _, keyed, _ = _solve("mppi", 0.5, 2, target)
  kept = mpc.next_solver_state("mppi", keyed, actions, jnp.asarray(True))
  np.testing.assert_array_equal(np.asarray(kept[0]), np.asarray(keyed[0]))
  assert not np.array_equal(np.asarray(keyed[0]), np.asarray(jax.random.PRNGKey(0)))


def test_a_program_of_several_solvers_takes_the_chosen_ones_step():
  target = _target([0.1, -0.08, 0.3])
  names = ("sgd", "levenberg_marquardt", "mppi")
  state = mpc.init_solver_state(names, jnp.zeros((T, 3)))
  for i, name in enumerate(names):
    mixed = jax.jit(lambda idx: mpc.solve_actions(
        MODEL, None, START, jnp.zeros((0, 3)), jnp.zeros(3), jnp.zeros((T, 3)), target,
        jnp.asarray(H), jnp.asarray(0.5), jnp.asarray(3), U_MAX, 3, names,
        optimizer_index=idx, state=state))(jnp.asarray(i))
    alone = _solve(name, 0.5, 3, target)
    np.testing.assert_allclose(np.asarray(mixed[0]), np.asarray(alone[0]), atol=1e-7)


def test_the_step_budget_is_a_traced_bound():
  target = _target([0.1, -0.08, 0.3])
  batched = jax.jit(jax.vmap(lambda n: mpc.solve_actions(
      MODEL, None, START, jnp.zeros((0, 3)), jnp.zeros(3), jnp.zeros((T, 3)), target,
      jnp.asarray(H), jnp.asarray(0.5), n, U_MAX, 10, "sgd")[0]))(jnp.array([0, 3, 10]))
  np.testing.assert_array_equal(np.asarray(batched[0]), 0.0)  # no steps, no change
  for i, n in enumerate((3, 10)):
    np.testing.assert_allclose(np.asarray(batched[i + 1]),
                               np.asarray(_solve("sgd", 0.5, n, target)[0]), atol=1e-7)
  with pytest.raises(ValueError, match="optimizer 'lbfgs'"):
    mpc.init_solver_state("lbfgs", jnp.zeros((T, 3)))


def test_levenberg_marquardt_refuses_a_step_that_does_not_lower_the_error():
  # X = (sum of u B)³ has no first-order effect at u = 0: the Gauss-Newton step is zero,
  # the error does not fall, and the damping grows instead (with no NaN from J Jᵀ = 0).
  class Cubic(LinearModel):
    def rollout(self, *args, **kwargs):
      return super().rollout(*args, **kwargs) ** 3

  cubic = Cubic(MODEL.b)
  target = _target([0.1, -0.08, 0.3])
  actions, state, loss = jax.jit(lambda: mpc.solve_actions(
      cubic, None, START, jnp.zeros((0, 3)), jnp.zeros(3), jnp.zeros((T, 3)), target,
      jnp.asarray(H), jnp.asarray(1e-3), jnp.asarray(1), U_MAX, 1, "levenberg_marquardt"))()
  np.testing.assert_array_equal(np.asarray(actions), 0.0)
  assert float(state[0]) == pytest.approx(4.0)
  assert np.isfinite(float(loss))


def test_one_solver_index_for_a_whole_batch_runs_only_that_solver():
  # Under vmap an index shared by the batch keeps lax.switch a branch (only the chosen
  # solver's work runs); an index per element turns it into a select that runs them all.
  target = _target([0.1, -0.08, 0.3])
  names = ("adam", "levenberg_marquardt", "mppi")

  def solve(actions, index):
    return mpc.solve_actions(MODEL, None, START, jnp.zeros((0, 3)), jnp.zeros(3), actions,
                             target, jnp.asarray(H), jnp.asarray(0.01), jnp.asarray(2), U_MAX, 2,
                             names, optimizer_index=index)[0]

  plans = jnp.zeros((3, T, 3))
  shared = jax.make_jaxpr(jax.vmap(solve, in_axes=(0, None)))(plans, jnp.asarray(1))
  per_task = jax.make_jaxpr(jax.vmap(solve))(plans, jnp.arange(3))
  assert "cond[" in str(shared) and "cond[" not in str(per_task)
  for i, name in enumerate(names):
    got = jax.jit(jax.vmap(solve, in_axes=(0, None)))(plans, jnp.asarray(i))
    alone = _solve(name, 0.01, 2, target)[0]
    np.testing.assert_allclose(np.asarray(got[0]), np.asarray(alone), atol=1e-7)


@pytest.mark.parametrize("change,needle", [
    ({"target": jnp.zeros((2,))}, r"target of shape \(2,\): expected \(2, 2\)"),
    ({"target": jnp.zeros((1, 2, 2))}, r"target of shape \(1, 2, 2\): expected \(2, 2\)"),
    ({"value": -0.1}, r"learning_rate=-0.1: must be finite and >= 0"),
    ({"value": float("nan")}, r"learning_rate=nan: must be finite"),
    ({"steps": -3}, r"n_steps=-3: must be finite and >= 0"),
    ({"u_max": -U_MAX}, r"u_max=\[-0.05, -0.05, -0.2\]: must be finite"),
    ({"u_max": U_MAX[:2]}, r"u_max of shape \(2,\): expected \(3,\)"),
])
def test_a_solve_of_misshapen_or_impossible_inputs_is_refused(change, needle):
  """Named, not broadcast against the prediction, run for no steps, or run backwards."""
  args = {"target": _target([0.1, -0.08, 0.3]), "value": 0.05, "steps": 5, "u_max": U_MAX,
          **change}
  with pytest.raises(ValueError, match=needle):
    mpc.solve_actions(MODEL, None, START, jnp.zeros((0, 3)), jnp.zeros(3), jnp.zeros((T, 3)),
                      args["target"], jnp.asarray(H), jnp.asarray(args["value"]),
                      jnp.asarray(args["steps"]), args["u_max"], 50, "sgd")
  with pytest.raises(ValueError, match=needle):  # the headroom study's solve, likewise
    mpc.plan_solve(MODEL, None, START, jnp.zeros((0, 3)), jnp.zeros(3), jnp.zeros((T, 3)),
                   args["target"], jnp.asarray(H), jnp.asarray(args["value"]),
                   args["steps"], args["u_max"], "sgd")
  if "target" in change:  # the shape error alone, likewise
    with pytest.raises(ValueError, match=needle):
      _error(jnp.zeros((T, 3)), change["target"])


def test_a_rate_or_step_count_of_zero_leaves_the_plan_where_it_is():
  """Zero is a plan left as it is (the headroom study's reference), not bad input."""
  plan = jnp.full((T, 3), 0.01)
  for value, steps in ((0.0, 5), (0.05, 0)):
    actions, _, _ = mpc.solve_actions(
        MODEL, None, START, jnp.zeros((0, 3)), jnp.zeros(3), plan, _target([0.1, 0.0, 0.0]),
        jnp.asarray(H), jnp.asarray(value), jnp.asarray(steps), U_MAX, 50, "sgd")
    np.testing.assert_array_equal(np.asarray(actions), np.asarray(plan))


def test_the_shape_rmse_of_two_different_shapes_is_refused():
  from dlom_jax.control.closed_loop import shape_rmse
  assert float(shape_rmse(jnp.zeros((5, 2)), jnp.ones((5, 2)))) == pytest.approx(np.sqrt(2))
  with pytest.raises(ValueError, match=r"shapes \(5, 2\) and \(2,\): the RMSE compares"):
    shape_rmse(jnp.zeros((5, 2)), jnp.ones(2))  # not broadcast to a distance
