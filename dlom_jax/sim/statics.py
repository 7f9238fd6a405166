"""The rod's static equilibria in closed form: the discrete elastica.

At rest the hinge at capsule end x_i = (x_i, y_i) (clamp first, x_0 = 0) carries the
moment that the clamp's wrench W = [Fx, Fy, Mz] exerts about it, so its angle is

    q_i = (-Mz + x_i Fy - y_i Fx) / k,        k = E I / l_seg,

and marching from the clamp (heading 0 along +x) through the hinges gives every capsule
end, the keypoints and the end-effector pose from W alone (:func:`static_chain`). The
wrench is therefore one global coordinate of the rod's equilibria (Bretl & McCarthy,
T-RO 2014, for the continuous elastica), and this recursion reproduces the MJX
simulator's settled states to about 0.02 mm (tested in ``tests/test_statics.py``).

Beside the forward map (the exact F2PT) this module has its inverse (the exact P2FT,
:func:`wrench_from_keypoints`, a small least-squares solve) and the checks that tell
whether the equilibrium at a wrench can be held by the gripper (:func:`check_wrench`):
inside the workspace, not crossing itself, and stable (a strict minimum of the bending
energy with the end pose held, :func:`stability_margin`). Every settled state of the
committed task suites passes them. Everything here is pure JAX: it jits, vmaps and
differentiates, and the stiffness may be traced.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dlom_jax.config import SimConfig
from dlom_jax.sim.scene import keypoint_weights

@struct.dataclass
class StaticShape:
  """The equilibrium at one wrench; every field has the wrench's leading axes (...)."""

  ends: jax.Array  # (..., n_capsules + 1, 2) capsule end points, the clamp first
  headings: jax.Array  # (..., n_capsules) heading of each capsule (rad), from +x
  keypoints: jax.Array  # (..., n_keypoints, 2)
  ee_pose: jax.Array  # (..., 3) [x, y, theta] of the grasped end


def _vectorize(fn, core_ndim: int):
  """Maps ``fn`` of one input with ``core_ndim`` trailing axes over any leading axes."""
  def mapped(x, *args):
    x = jnp.asarray(x)
    lead = x.shape[:x.ndim - core_ndim]
    flat = x.reshape((-1,) + x.shape[x.ndim - core_ndim:])
    out = jax.vmap(lambda v: fn(v, *args))(flat)
    return jax.tree_util.tree_map(lambda o: o.reshape(lead + o.shape[1:]), out)
  return mapped


def _check_last(x: Any, size: int, what: str) -> jax.Array:
  x = jnp.asarray(x)
  if x.ndim < 1 or x.shape[-1] != size:
    raise ValueError(f"{what} of shape {x.shape}: expected (..., {size})")
  if not jnp.issubdtype(x.dtype, jnp.floating):
    x = x.astype(float)
  _check_finite(x, what)
  return x


def _check_finite(x: jax.Array, what: str) -> None:
  """A concrete input must be finite: a NaN would come back as a NaN shape or wrench."""
  if not isinstance(x, jax.core.Tracer):
    bad = ~np.isfinite(np.asarray(x))
    if bad.any():
      first = np.argwhere(bad)[0].tolist()
      raise ValueError(f"{what} of shape {x.shape} is not finite ({int(bad.sum())} non-finite "
                       f"values, the first at index {first})")


def _stiffness(cfg: SimConfig, stiffness) -> Any:
  """The hinge stiffness k (N m / rad): ``cfg``'s rod when None, else one positive finite
  number (a traced scalar is taken as it is)."""
  if stiffness is None:
    return cfg.bending_stiffness
  k = jnp.asarray(stiffness)
  if k.ndim != 0:
    raise ValueError(f"stiffness of shape {k.shape}: expected one scalar k (N m / rad per "
                     "hinge); map over rods with jax.vmap")
  if not isinstance(k, jax.core.Tracer) and not (np.isfinite(k) and float(k) > 0):
    value = stiffness if isinstance(stiffness, (int, float)) else np.asarray(stiffness).tolist()
    raise ValueError(f"stiffness={value!r}: need a positive, finite k (N m / rad per hinge)")
  return stiffness


def _check_count(n: Any, what: str) -> int:
  if isinstance(n, bool) or int(n) != n or n < 1:
    raise ValueError(f"{what}={n!r}: need a whole number >= 1")
  return int(n)


def _check_margin_size(cfg: SimConfig) -> None:
  # The margin lives on the hinge motions that keep the grasped end's three coordinates
  # still: with three hinges or fewer there are none.
  if cfg.n_capsules < 4:
    raise ValueError(f"sim.n_capsules={cfg.n_capsules}: the stability margin needs at least "
                     "4 capsules (hinge motions that keep the grasped end still)")


def _chain_one(wrench: jax.Array, cfg: SimConfig, stiffness) -> tuple[jax.Array, jax.Array]:
  fx, fy, mz = wrench[0], wrench[1], wrench[2]
  seg = cfg.segment_length

  def hinge(carry, _):
    point, heading = carry
    heading = heading + (-mz + point[0] * fy - point[1] * fx) / stiffness
    point = point + seg * jnp.stack([jnp.cos(heading), jnp.sin(heading)])
    return (point, heading), (point, heading)

  zero = jnp.zeros((), wrench.dtype)
  _, (points, headings) = jax.lax.scan(hinge, (jnp.zeros(2, wrench.dtype), zero), None,
                                       length=cfg.n_capsules)
  return jnp.concatenate([jnp.zeros((1, 2), wrench.dtype), points]), headings


def static_chain(cfg: SimConfig, wrench: Any, stiffness: Optional[Any] = None) -> StaticShape:
  """The equilibrium held by the clamp's ``wrench`` (..., 3) = [Fx, Fy, Mz].

  ``stiffness`` (N m / rad per hinge, may be traced) defaults to the rod of ``cfg``.
  """
  wrench = _check_last(wrench, 3, "wrench")
  k = _stiffness(cfg, stiffness)
  ends, headings = _vectorize(lambda w: _chain_one(w, cfg, k), 1)(wrench)
  lo, hi, frac = keypoint_weights(cfg)
  frac = frac[:, None]
  keypoints = (1.0 - frac) * ends[..., lo, :] + frac * ends[..., hi, :]
  ee_pose = jnp.concatenate([ends[..., -1, :], headings[..., -1:]], axis=-1)
  return StaticShape(ends, headings, keypoints, ee_pose)


def keypoints_from_wrench(cfg: SimConfig, wrench: Any, stiffness=None) -> jax.Array:
  """The exact F2PT: keypoints (..., K, 2) of the equilibrium at ``wrench`` (..., 3)."""
  return static_chain(cfg, wrench, stiffness).keypoints


def _linear_guess(keypoints: jax.Array, cfg: SimConfig, stiffness) -> jax.Array:
  """The wrench whose moment line best explains the keypoint polyline's turning.

  Between the midpoints of chords j - 1 and j the rod turns by about
  ds * m(x_j) / EI, with m linear in W, so the turning of the K - 1 chords gives K - 1
  linear equations in the three unknowns (the first: from the clamp's heading 0 to the
  middle of chord 0, with the moment -Mz at the clamp).
  """
  k_pts = keypoints.shape[0]
  ds = cfg.length / (k_pts - 1)
  ei = stiffness * cfg.segment_length
  chords = jnp.diff(keypoints, axis=0)
  heading = jnp.unwrap(jnp.arctan2(chords[:, 1], chords[:, 0]))
  turn = jnp.concatenate([heading[:1], jnp.diff(heading)]) * ei
  at = jnp.concatenate([keypoints[:1], keypoints[1:-1]])  # where the moment is read
  span = jnp.concatenate([jnp.full((1,), ds / 2), jnp.full((k_pts - 2,), ds)])
  # m(x) = -Mz + x Fy - y Fx, so row j is span_j * [-y_j, x_j, -1].
  a = span[:, None] * jnp.stack([-at[:, 1], at[:, 0], -jnp.ones(k_pts - 1)], axis=-1)
  return jnp.linalg.lstsq(a, turn)[0]


_WRENCH_SCALE = (1e-2, 1e-2, 1e-3)  # N, N, N m: the paper rod's typical clamp wrench


def _lm_fit(z, residual, iterations: int):
  """``iterations`` Levenberg-Marquardt steps on |residual(z)|^2 over the three unknowns."""
  def step(carry, _):
    z, damping = carry
    r = residual(z)
    jac = jax.jacfwd(residual)(z)
    jtj = jac.T @ jac
    dz = -jnp.linalg.solve(jtj + damping * jnp.diag(jnp.diag(jtj) + 1e-12), jac.T @ r)
    better = jnp.sum(jnp.square(residual(z + dz))) < jnp.sum(jnp.square(r))
    # Accept and trust the local model more, or refuse and trust it less.
    return (jnp.where(better, z + dz, z), jnp.where(better, damping * 0.3, damping * 10.0)), None

  (z, _), _ = jax.lax.scan(step, (z, jnp.asarray(1e-3, z.dtype)), None, length=iterations)
  return z


def _inverse_one(keypoints: jax.Array, cfg: SimConfig, stiffness, iterations: int):
  scale = jnp.asarray(_WRENCH_SCALE, keypoints.dtype)
  n = keypoints.shape[0]

  def residual_upto(upto):
    weight = (jnp.arange(n) < upto).astype(keypoints.dtype)[:, None]
    return lambda z: ((keypoints_from_wrench(cfg, z * scale, stiffness) - keypoints)
                      * weight).reshape(-1)

  # The shape's sensitivity to the force grows with the lever arm along the rod, and on a
  # long loop the linear estimate is off by enough to land a fit of all keypoints on
  # another branch. Fitting the keypoints near the clamp first and adding the others a
  # few at a time stays on the right one (a form of multiple shooting).
  z = _linear_guess(keypoints, cfg, stiffness) / scale
  for upto in list(range(3, n, 2)) + [n]:
    z = _lm_fit(z, residual_upto(upto), iterations)
  r = residual_upto(n)(z).reshape(-1, 2)
  return z * scale, jnp.sqrt(jnp.mean(jnp.sum(jnp.square(r), axis=-1)))


def wrench_from_keypoints(cfg: SimConfig, keypoints: Any, stiffness=None, iterations: int = 8,
                          return_residual: bool = False):
  """The exact P2FT: the wrench (..., 3) whose equilibrium best fits ``keypoints`` (..., K, 2).

  A least-squares fit of the forward map's keypoints to the given ones over the three
  unknowns: Levenberg-Marquardt from the linear estimate of :func:`_linear_guess`, on the
  keypoints nearest the clamp first, then on more (``iterations`` steps per stage). On the
  committed suites' 220 equilibria it recovers the wrench to 1e-6 N and the keypoints to
  0.02 mm. Three unknowns need no general solver. With ``return_residual`` it also
  returns the fit's keypoint RMSE (m): near zero for a real equilibrium, large for a
  shape that no wrench holds (a learned F2PT's output, say).
  """
  keypoints = jnp.asarray(keypoints)
  if keypoints.ndim < 2 or keypoints.shape[-2:] != (cfg.n_keypoints, 2):
    raise ValueError(f"keypoints of shape {keypoints.shape}: expected (..., {cfg.n_keypoints}, 2)")
  if not jnp.issubdtype(keypoints.dtype, jnp.floating):
    keypoints = keypoints.astype(float)
  _check_finite(keypoints, "keypoints")
  k = _stiffness(cfg, stiffness)
  iterations = _check_count(iterations, "iterations")
  wrench, rmse = _vectorize(lambda x: _inverse_one(x, cfg, k, iterations), 2)(keypoints)
  return (wrench, rmse) if return_residual else wrench


def _segments_cross(points: jax.Array) -> jax.Array:
  """Whether the polyline (P, 2) crosses itself (non-adjacent segments intersect)."""
  p, q = points[:-1], points[1:]
  i, j = np.triu_indices(p.shape[0], k=2)

  def cross(o, u, v):
    return (u[..., 0] - o[..., 0]) * (v[..., 1] - o[..., 1]) - (u[..., 1] - o[..., 1]) * (
        v[..., 0] - o[..., 0])

  a, b, c, d = p[i], q[i], p[j], q[j]
  return jnp.any((cross(a, b, c) * cross(a, b, d) < 0) & (cross(c, d, a) * cross(c, d, b) < 0))


def self_intersects(points: Any) -> jax.Array:
  """(...,) whether each polyline (..., P, 2) crosses itself (traceable)."""
  return _vectorize(_segments_cross, 2)(jnp.asarray(points))


def _margin_one(wrench, cfg: SimConfig, stiffness):
  _, headings = _chain_one(wrench, cfg, stiffness)
  seg = cfg.segment_length
  # d(end pose)/dq_a, with the tail sums over the capsules from hinge a to the grasped end.
  tail_s = jnp.cumsum((seg * jnp.sin(headings))[::-1])[::-1]
  tail_c = jnp.cumsum((seg * jnp.cos(headings))[::-1])[::-1]
  jac = jnp.stack([-tail_s, tail_c, jnp.ones_like(headings)])  # (3, N)
  n = headings.shape[0]
  later = np.maximum.outer(np.arange(n), np.arange(n))
  # The Lagrangian's Hessian: the springs' k I minus the curvature of the end position
  # weighted by the gripper's force, which balances the clamp's (-Fx, -Fy). A rod pushed
  # along itself (Fx > 0 on a straight one) loses curvature; pulled, it gains.
  hess = (stiffness * jnp.eye(n, dtype=headings.dtype) - wrench[0] * tail_c[later]
          - wrench[1] * tail_s[later])
  # ...on the hinge motions that keep the end pose where the gripper holds it.
  null = jnp.linalg.svd(jac, full_matrices=True)[2][3:].T  # (N, N - 3)
  return jnp.linalg.eigvalsh(null.T @ hess @ null)[0] / stiffness


def stability_margin(cfg: SimConfig, wrench: Any, stiffness=None) -> jax.Array:
  """(...,) the smallest curvature of the bending energy, over k, along the hinge motions
  that keep the grasped end still: positive where the equilibrium at ``wrench`` is stable.

  This is the second-order condition of the energy minimum under the gripper's three
  constraints. It agrees with Bretl and McCarthy's conjugate-point test (det of
  d(pose of end i)/dW keeps one sign along the rod) on random wrenches in float64, and
  unlike that test's determinants it stays well conditioned in float32 near a fold.
  """
  wrench = _check_last(wrench, 3, "wrench")
  _check_margin_size(cfg)
  k = _stiffness(cfg, stiffness)
  return _vectorize(lambda w: _margin_one(w, cfg, k), 1)(wrench)


def is_stable(cfg: SimConfig, wrench: Any, stiffness=None, tol: float = 1e-3) -> jax.Array:
  """(...,) whether the equilibrium at ``wrench`` is stable (margin above ``tol``)."""
  return stability_margin(cfg, wrench, stiffness) > tol


@struct.dataclass
class WrenchCheck:
  """Why the equilibrium at a wrench can or cannot be a waypoint; fields (...,) bool."""

  reachable: jax.Array  # the grasped end lies inside the workspace radius
  angle_ok: jax.Array  # |theta| of the grasped end within sim.max_ee_angle
  crosses_itself: jax.Array  # the capsule chain intersects itself
  stable: jax.Array  # the energy is a strict minimum with the end pose held (is_stable)

  @property
  def feasible(self) -> jax.Array:
    return self.reachable & self.angle_ok & ~self.crosses_itself & self.stable


def check_wrench(cfg: SimConfig, wrench: Any, stiffness=None) -> WrenchCheck:
  """Whether the gripper can hold the rod at the equilibrium of ``wrench`` (..., 3)."""
  from dlom_jax.sim.env import workspace_radius

  shape = static_chain(cfg, wrench, stiffness)
  radius = jnp.linalg.norm(shape.ee_pose[..., :2], axis=-1)
  return WrenchCheck(
      reachable=radius <= workspace_radius(cfg),
      angle_ok=jnp.abs(shape.ee_pose[..., 2]) <= cfg.max_ee_angle,
      crosses_itself=self_intersects(shape.ends),
      stable=is_stable(cfg, wrench, stiffness))


@dataclasses.dataclass(frozen=True)
class ExactRepresentation:
  """The exact static map with a learned transformer's interface, ``predict(params, x)``.

  ``name`` is ``"exact_p2ft"`` (flat keypoints (..., 2K) -> wrench (..., 3)) or
  ``"exact_f2pt"`` (wrench -> flat keypoints). ``params`` is ignored (pass ``None``): the
  map has none. An oracle for the planner, so that a Table I row measures force-space
  planning apart from the learned models' error.
  """

  name: str
  sim: SimConfig

  def __post_init__(self):
    if self.name not in ("exact_p2ft", "exact_f2pt"):
      raise ValueError(f"exact map {self.name!r}: choose exact_p2ft or exact_f2pt")

  def predict(self, params: Any, x: jax.Array, key: Any = None) -> jax.Array:
    del params, key
    k = self.sim.n_keypoints
    if self.name == "exact_f2pt":
      kp = keypoints_from_wrench(self.sim, x)
      return kp.reshape(kp.shape[:-2] + (2 * k,))
    x = jnp.asarray(x)
    if x.shape[-1] != 2 * k:
      raise ValueError(f"keypoints of shape {x.shape}: expected (..., {2 * k}) flat")
    return wrench_from_keypoints(self.sim, x.reshape(x.shape[:-1] + (k, 2)))


def _tip_one(wrench, cfg: SimConfig, stiffness):
  ends, headings = _chain_one(wrench, cfg, stiffness)
  return jnp.concatenate([ends[-1], headings[-1:]])


def follow_path(cfg: SimConfig, start_bend: Any, ee_pose: Any, n_steps: int,
                iterations: int = 6, stiffness=None, tol: float = 1e-4):
  """The quasi-static equilibrium reached by moving the gripper from the arc that turns by
  ``start_bend`` straight to ``ee_pose`` (3,) in pose space, in ``n_steps`` equal steps.

  At each step Newton's method solves tip_pose(W) = the step's pose for the wrench W,
  from the last step's wrench: numerical continuation along the path that
  :meth:`dlom_jax.sim.DLOEnv.equilibrium` drives the simulator (with near-critical
  damping) along. Where the path passes a fold the simulator's rod snaps to another
  branch; the continuation cannot follow and reports it. Returns (wrench (3,), ok): ok
  when every step converged (pose residual below ``tol``, m and rad) and the end is stable.
  Batched over leading axes of ``start_bend`` (...) and ``ee_pose`` (..., 3).
  """
  _check_margin_size(cfg)
  k = _stiffness(cfg, stiffness)
  n_steps = _check_count(n_steps, "n_steps")
  iterations = _check_count(iterations, "iterations")
  scale = jnp.asarray(_WRENCH_SCALE)

  def one(bend, pose):
    q = bend / cfg.n_capsules
    start = jnp.stack([jnp.sum(cfg.segment_length * jnp.cos(q * jnp.arange(1, cfg.n_capsules + 1))),
                       jnp.sum(cfg.segment_length * jnp.sin(q * jnp.arange(1, cfg.n_capsules + 1))),
                       bend])
    z0 = jnp.stack([0.0, 0.0, -k * q]).astype(pose.dtype) / scale

    def newton(z, goal):
      def body(z, _):
        r = _tip_one(z * scale, cfg, k) - goal
        jac = jax.jacfwd(lambda v: _tip_one(v * scale, cfg, k))(z)
        return z - jnp.linalg.solve(jac, r), None
      z, _ = jax.lax.scan(body, z, None, length=iterations)
      return z, jnp.max(jnp.abs(_tip_one(z * scale, cfg, k) - goal))

    def step(carry, t):
      z, worst = carry
      z, res = newton(z, start + t * (pose - start))
      return (z, jnp.maximum(worst, jnp.where(jnp.isfinite(res), res, jnp.inf))), None

    ts = jnp.arange(1, n_steps + 1, dtype=pose.dtype) / n_steps
    (z, worst), _ = jax.lax.scan(step, (z0, jnp.zeros((), pose.dtype)), ts)
    wrench = z * scale
    return wrench, (worst < tol) & (_margin_one(wrench, cfg, k) > 1e-3)

  bend = jnp.asarray(start_bend, float)
  _check_finite(bend, "start_bend")
  pose = _check_last(ee_pose, 3, "ee_pose")
  lead = pose.shape[:-1]
  w, ok = jax.vmap(one)(jnp.broadcast_to(bend, lead).reshape(-1), pose.reshape(-1, 3))
  return w.reshape(lead + (3,)), ok.reshape(lead)
