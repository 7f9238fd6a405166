"""The exact static map (the discrete elastica) against MJX's settled states, its inverse,
and the checks that tell which equilibria the gripper can hold."""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlom_jax.config import get_preset
from dlom_jax.sim import statics

SUITES = Path(__file__).resolve().parent.parent / "results" / "tasks_paper.npz"
# Settled states: MJX's equilibria (float32) agree with the recursion to this.
SETTLED_TOL_M = 1e-4


@pytest.fixture(scope="module")
def settled():
  """The committed task suites' 220 start and target equilibria, settled in MJX (paper rod)."""
  with np.load(SUITES) as z:
    # The starts first: their joint positions are kept too.
    order = [(s, w) for w in ("start", "target") for s in ("paper", "extended")]
    kp = np.concatenate([z[f"{s}/{w}_keypoints"] for s, w in order])
    wrench = np.concatenate([z[f"{s}/{w}_wrench"] for s, w in order])
    qpos = np.concatenate([z[f"{s}/start_qpos"] for s in ("paper", "extended")])
  return get_preset("paper").sim, kp, wrench, qpos


def test_the_recursion_reproduces_mjx_equilibria_from_their_wrench(settled):
  sim, kp, wrench, qpos = settled
  shape = jax.jit(lambda w: statics.static_chain(sim, w))(wrench)
  error = np.linalg.norm(np.asarray(shape.keypoints) - kp, axis=-1).mean(-1)
  # The sensor's float32 wrench fixes most shapes to 0.01 mm; near a fold, where the shape
  # is most sensitive to the force, its rounding alone moves the grasped end further.
  assert np.median(error) < 0.2 * SETTLED_TOL_M, np.median(error)
  assert (error < SETTLED_TOL_M).mean() >= 0.9, np.sort(error)[-25:]
  # The hinge angles themselves, for the starts (whose MJX joint positions are kept).
  n = sim.n_capsules
  q = np.diff(np.asarray(shape.headings[:len(qpos)]), prepend=0.0, axis=-1)
  assert np.median(np.abs(q - qpos[:, :n]).max(-1)) < 1e-4


def test_the_inverse_recovers_the_wrench_of_every_settled_shape(settled):
  sim, kp, wrench, _ = settled
  fitted, residual = jax.jit(lambda x: statics.wrench_from_keypoints(
      sim, x, return_residual=True))(kp)
  # Every settled shape is an equilibrium of the recursion within the tolerance, and its
  # wrench is the sensor's.
  assert np.asarray(residual).max() < SETTLED_TOL_M, np.asarray(residual).max()
  np.testing.assert_allclose(np.asarray(fitted), wrench, atol=2e-5)
  again = np.asarray(statics.keypoints_from_wrench(sim, fitted))
  assert np.linalg.norm(again - kp, axis=-1).max() < SETTLED_TOL_M
  # A shape no wrench holds (a rod stretched by 10%) leaves a large residual.
  _, stretched = statics.wrench_from_keypoints(sim, kp[0] * 1.1, return_residual=True)
  assert float(stretched) > 10 * SETTLED_TOL_M


def _euler_buckling_load(sim):
  """Clamped at both ends (the gripper holds position and angle): 4 pi^2 EI / L^2."""
  ei = sim.bending_stiffness * sim.segment_length
  return 4 * np.pi ** 2 * ei / sim.length ** 2


def test_stability_is_the_buckling_of_a_straight_rod_and_holds_for_settled_states(settled):
  sim, _, wrench, _ = settled
  assert bool(jnp.all(statics.is_stable(sim, wrench)))  # MJX settled into each of them
  load = _euler_buckling_load(sim)
  push = lambda f: float(statics.stability_margin(sim, jnp.array([f, 0.0, 0.0])))  # noqa: E731
  # The clamp pushes the straight rod along +x: stable below the Euler load, not above.
  assert push(0.95 * load) > 0 > push(1.05 * load)
  assert push(-10 * load) > push(0.0) > push(0.5 * load)  # tension stiffens it


def _conjugate_point_test(sim, wrench, h=1e-6):
  """Bretl and McCarthy's test in float64: det(d pose_i / dW) keeps one sign for i >= 3."""
  k, seg = sim.bending_stiffness, sim.segment_length

  def poses(w):
    point, heading, out = np.zeros(2), 0.0, []
    for _ in range(sim.n_capsules):
      heading += (-w[2] + point[0] * w[1] - point[1] * w[0]) / k
      point = point + seg * np.array([np.cos(heading), np.sin(heading)])
      out.append([*point, heading])
    return np.array(out)

  scale = np.array([1e-2, 1e-2, 1e-3])
  jac = np.stack([(poses(wrench + h * scale[j] * np.eye(3)[j])
                   - poses(wrench - h * scale[j] * np.eye(3)[j])) / (2 * h * scale[j])
                  for j in range(3)], axis=-1)
  dets = np.linalg.det(jac[2:])
  return bool(np.all(np.sign(dets) == np.sign(dets[-1])))


def test_stability_agrees_with_the_conjugate_point_test(settled):
  sim, _, wrench, _ = settled
  rng = np.random.default_rng(0)
  base = wrench[rng.integers(len(wrench), size=60)].astype(np.float64)
  spread = np.abs(wrench).mean(0) * rng.uniform(0, 3, (60, 1))
  random = base + rng.normal(size=(60, 3)) * spread
  ours = np.asarray(statics.is_stable(sim, jnp.asarray(random, jnp.float32)))
  theirs = np.array([_conjugate_point_test(sim, w) for w in random])
  assert 5 <= (~theirs).sum() <= 55  # both kinds are in the sample
  np.testing.assert_array_equal(ours, theirs)


def test_check_wrench_names_why_a_waypoint_cannot_be_held():
  sim = get_preset("paper").sim
  load = _euler_buckling_load(sim)
  pulled = jnp.array([-2 * load, 0.0, 0.0])  # straight, its end at 1 m > 0.95 m
  curled = jnp.array([0.0, 0.0, -2.3 * np.pi * sim.bending_stiffness / sim.n_capsules])
  pushed = jnp.array([2 * load, 0.0, 0.0])  # straight too, and past buckling
  fine = jnp.array([0.0, 0.0, -0.5 * np.pi * sim.bending_stiffness / sim.n_capsules])
  c = statics.check_wrench(sim, jnp.stack([pulled, curled, pushed, fine]))
  np.testing.assert_array_equal(np.asarray(c.reachable), [False, True, False, True])
  np.testing.assert_array_equal(np.asarray(c.crosses_itself), [False, True, False, False])
  np.testing.assert_array_equal(np.asarray(c.angle_ok), [True, False, True, True])
  np.testing.assert_array_equal(np.asarray(c.stable), [True, True, False, True])
  np.testing.assert_array_equal(np.asarray(c.feasible), [False, False, False, True])


def test_the_exact_map_as_a_transformer_jits_vmaps_and_differentiates():
  sim = get_preset("test").sim
  f2pt, p2ft = (statics.ExactRepresentation(n, sim) for n in ("exact_f2pt", "exact_p2ft"))
  wrench = jnp.array([[0.002, -0.001, -0.0004], [0.0, 0.001, 0.0003]])
  flat = jax.jit(lambda w: f2pt.predict(None, w))(wrench)
  assert flat.shape == (2, 2 * sim.n_keypoints)
  np.testing.assert_allclose(np.asarray(jax.jit(lambda x: p2ft.predict(None, x))(flat)),
                             np.asarray(wrench), atol=1e-7)
  grad = jax.grad(lambda w: jnp.sum(f2pt.predict(None, w) ** 2))(wrench[0])
  assert np.isfinite(np.asarray(grad)).all() and np.abs(np.asarray(grad)).max() > 1.0
  with pytest.raises(ValueError, match=r"expected \(\.\.\., 10\) flat"):
    p2ft.predict(None, jnp.zeros(8))
  with pytest.raises(ValueError, match=r"wrench of shape \(2,\)"):
    statics.static_chain(sim, jnp.zeros(2))
  with pytest.raises(ValueError, match="exact map 'p2ft'"):
    statics.ExactRepresentation("p2ft", sim)


def test_bad_stiffness_counts_and_rods_are_named():
  """A stiffness that is zero, negative, NaN or one per item, a count of steps or
  iterations below one, and a rod too short for the stability margin are refused by name,
  not turned into NaN shapes, a stable-looking margin or a shape that never moved."""
  sim = get_preset("test").sim
  k = sim.bending_stiffness
  wrench = jnp.array([1e-3, 2e-3, -5e-4])
  for bad in (0.0, -k, float("nan")):
    with pytest.raises(ValueError, match=f"stiffness={bad!r}: need a positive, finite k"):
      statics.static_chain(sim, wrench, stiffness=bad)
  with pytest.raises(ValueError, match="stiffness of shape \\(2,\\): expected one scalar"):
    statics.stability_margin(sim, jnp.stack([wrench, wrench]), stiffness=jnp.array([k, 2 * k]))
  # Traced (under vmap) a scalar stiffness is taken as it is.
  heads = jax.vmap(lambda s: statics.static_chain(sim, wrench, s).headings)(jnp.array([k, 2 * k]))
  np.testing.assert_allclose(np.asarray(heads[1]),
                             np.asarray(statics.static_chain(sim, wrench, 2 * k).headings),
                             rtol=1e-5)
  with pytest.raises(ValueError, match="n_steps=0: need a whole number >= 1"):
    statics.follow_path(sim, np.pi / 2, jnp.array([0.5, 0.3, 1.0]), 0)
  with pytest.raises(ValueError, match="start_bend of shape \\(\\) is not finite"):
    statics.follow_path(sim, np.nan, jnp.array([0.5, 0.3, 1.0]), 5)  # not a NaN wrench
  with pytest.raises(ValueError, match="iterations=0: need a whole number >= 1"):
    statics.wrench_from_keypoints(sim, statics.keypoints_from_wrench(sim, wrench), iterations=0)
  short = dataclasses.replace(sim, n_capsules=3, n_keypoints=3)
  with pytest.raises(ValueError, match="sim.n_capsules=3: the stability margin needs at least 4"):
    statics.check_wrench(short, wrench)
