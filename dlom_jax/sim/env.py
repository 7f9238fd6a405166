"""Pure functional MJX environment of the planar rod.

``env = DLOEnv(cfg)`` holds only static things: the config, the compiled C model and
its MJX copy. ``reset`` and ``step`` are pure functions of (state, action, model), so
they compose with ``jit``, ``vmap`` over environments, and ``vmap`` over physical
parameters (see :meth:`DLOEnv.with_params`).

Conventions (world frame, SI units):
  * keypoints (n_keypoints, 2): evenly spaced by arc length, from the clamped end
    (keypoint 0, at the origin) to the grasped end (last keypoint).
  * ee_pose (3,) = [x, y, theta]: the end-effector pose; theta is the angle of the
    rod's tangent at the grasped end, 0 when the rod lies straight along +x.
  * u (3,) = [dx, dy, dtheta]: end-effector velocity in the world frame, clipped to
    +-u_max and held constant over the control step, so the end-effector moves
    linearly over the physics substeps.
  * wrench (3,) = [Fx, Fy, Mz]: the wrench that the clamp applies to the rod's fixed
    end, moment about the origin. At static equilibrium it balances the gripper's
    wrench, and the bending moment k q_i at every hinge i at x_i equals
    -Mz + x_i Fy - y_i Fx (tested in tests/test_sim.py).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import math
from typing import Any, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

# MJX prints "Failed to import warp" at import when its optional Warp backend is absent,
# which it is on every machine this package targets: keep the message out of every run.
with contextlib.redirect_stdout(io.StringIO()):
  from mujoco import mjx

from dlom_jax.config import SimConfig
from dlom_jax.sim import scene


class SimulationError(RuntimeError):
  """The simulation became unstable or produced non-finite values."""


class WorkspaceError(ValueError):
  """An end-effector pose the rod cannot reach."""


@struct.dataclass
class State:
  """Environment state; every field has a leading batch axis when vmapped."""

  data: mjx.Data
  ee_pose: jax.Array  # (3,) commanded end-effector pose [x, y, theta]
  keypoints: jax.Array  # (n_keypoints, 2)
  wrench: jax.Array  # (3,) [Fx, Fy, Mz] applied by the clamp to the rod
  time: jax.Array  # () seconds since reset
  # () sticky: a non-finite value or a weld error above cfg.max_weld_error was seen.
  unstable: jax.Array
  # () the last command would have left the workspace and was projected back onto it.
  ee_clipped: jax.Array
  # (3,) the velocity actually applied in the last step (after clipping/projection).
  applied_u: jax.Array


# MuJoCo's integration state (mjSTATE_INTEGRATION, except its plastic state, which
# mjx.Data lacks): the fields of mjx.Data that a step reads. In this scene every other
# field is recomputed by the step's forward pass before it is read (its sensors are all
# enabled; a disabled sensor's sensordata would persist), which the resume test in
# tests/test_control.py checks bit for bit; tests/test_sim.py checks the list against
# MuJoCo's flags.
INTEGRATION_FIELDS = ("time", "qpos", "qvel", "act", "history", "qacc_warmstart",
                      "plugin_state", "ctrl", "qfrc_applied", "xfrc_applied", "eq_active",
                      "mocap_pos", "mocap_quat", "userdata")


def derived_data_mask(tree: Any) -> Any:
  """``tree`` with each leaf replaced by True where it lies in an ``mjx.Data`` outside
  the integration state (:data:`INTEGRATION_FIELDS`), False elsewhere: the leaves that a
  saved state may leave out, since the next step recomputes them before reading them."""
  def mark(x):
    if not isinstance(x, mjx.Data):
      return False
    derived = jax.tree_util.tree_map(lambda _: True, x)
    return derived.replace(**{f: jax.tree_util.tree_map(lambda _: False, getattr(x, f))
                              for f in INTEGRATION_FIELDS})
  return jax.tree_util.tree_map(mark, tree, is_leaf=lambda x: isinstance(x, mjx.Data))


def arc_qpos(cfg: SimConfig, bend: jax.Array) -> jax.Array:
  """Hinge angles (n_capsules,) of a circular arc that turns by ``bend`` radians.

  A constant-curvature arc is an exact equilibrium of the discrete rod under a pure
  end moment, so it is a valid, already settled reset state.
  """
  return jnp.full((cfg.n_capsules,), 1.0, float) * (jnp.asarray(bend) / cfg.n_capsules)


def arc_tip_pose(cfg: SimConfig, bend: float) -> np.ndarray:
  """End-effector pose [x, y, theta] of :func:`arc_qpos` (exact for the discrete chain)."""
  q = bend / cfg.n_capsules
  angles = q * np.arange(1, cfg.n_capsules + 1)
  x = cfg.segment_length * np.cos(angles).sum()
  y = cfg.segment_length * np.sin(angles).sum()
  return np.array([x, y, bend])


def _check_poses(cfg: SimConfig, ee_poses: Any) -> np.ndarray:
  """A batch of concrete poses (..., 3) as (B, 3), B >= 1."""
  flat = check_pose(cfg, ee_poses).reshape(-1, 3)
  if not len(flat):
    raise WorkspaceError(f"ee_poses of shape {np.shape(ee_poses)}: no pose to settle at")
  return flat


def workspace_radius(cfg: SimConfig) -> float:
  """Largest reachable distance of the end-effector from the clamp (m)."""
  return (1.0 - cfg.workspace_margin) * cfg.length


def travel_steps(start_pose: Any, target_pose: Any, cfg: SimConfig) -> np.ndarray:
  """(...,) control steps the gripper needs from ``start_pose`` to ``target_pose`` (..., 3)
  at u_max, each axis at its own limit: what :meth:`DLOEnv.move_command`'s straight line
  takes, and a lower bound on any strategy's episode.

  The angle is not wrapped: turning the gripper through a full turn winds the rod.
  """
  start, target = (np.asarray(p, np.float64) for p in (start_pose, target_pose))
  for name, p in (("start_pose", start), ("target_pose", target)):
    if p.ndim == 0 or p.shape[-1] != 3:
      raise WorkspaceError(f"{name} of shape {p.shape}: expected (..., 3) = [x, y, theta]")
    if not np.isfinite(p).all():  # NaN would count as -2**63 steps, a feasible task
      raise WorkspaceError(f"{name} {p.tolist()}: not finite")
  move = np.abs(target - start)
  per_step = np.asarray(cfg.u_max, np.float64) * cfg.control_dt
  return np.ceil(np.max(move / per_step, axis=-1) - 1e-9).astype(np.int64)


def check_pose(cfg: SimConfig, pose: Any) -> np.ndarray:
  """Validates concrete end-effector pose(s) (..., 3); raises WorkspaceError naming the pose."""
  pose = np.asarray(pose, dtype=np.float64)
  if pose.ndim == 0 or pose.shape[-1] != 3:
    raise WorkspaceError(f"ee_pose of shape {pose.shape}: expected (..., 3) = [x, y, theta]")
  if not np.isfinite(pose).all():
    raise WorkspaceError(f"ee_pose {pose.tolist()}: not finite")
  flat = pose.reshape(-1, 3)
  radius = np.hypot(flat[:, 0], flat[:, 1])
  # Poses computed in float32 (a sampled destination) may round past a bound by 1e-7.
  tol = 1e-6
  bad = np.nonzero(radius > workspace_radius(cfg) + tol)[0]
  if bad.size:
    i = bad[0]
    raise WorkspaceError(
        f"ee_pose {flat[i].tolist()} is unreachable: its distance from the clamp "
        f"{radius[i]:.4f} m exceeds the workspace radius {workspace_radius(cfg):.4f} m "
        f"((1 - sim.workspace_margin) * sim.length)")
  bad = np.nonzero(np.abs(flat[:, 2]) > cfg.max_ee_angle + tol)[0]
  if bad.size:
    i = bad[0]
    raise WorkspaceError(
        f"ee_pose {flat[i].tolist()} is out of the workspace: |theta| = {abs(flat[i, 2]):.4f} "
        f"rad exceeds sim.max_ee_angle = {cfg.max_ee_angle:.4f} rad")
  return pose


@dataclasses.dataclass(frozen=True)
class Workspace:
  """The end-effector's limits: what a command may do in one control step."""

  u_max: tuple[float, float, float]  # m/s, m/s, rad/s
  control_dt: float  # s
  radius: float  # m, the largest distance of the end-effector from the clamp
  max_angle: float  # rad, the largest |theta|

  @classmethod
  def of(cls, cfg: SimConfig) -> "Workspace":
    return cls(tuple(float(v) for v in cfg.u_max), float(cfg.control_dt),
               float(workspace_radius(cfg)), float(cfg.max_ee_angle))


def project_command(ws: Workspace, pose: jax.Array, u: jax.Array
                    ) -> tuple[jax.Array, jax.Array, jax.Array]:
  """The pose a command reaches in one control step: (next pose, applied u, projected?).

  ``u`` (3,) is clipped to ±u_max; if the pose it reaches leaves the workspace, the next
  pose is the reachable one nearest to it, i.e. the nearest point of the disc of radius
  ``ws.radius`` within one step of ±u_max·dt of ``pose`` (and theta is clipped to
  ±``ws.max_angle``). So the applied velocity never exceeds u_max on any axis, as a
  plain radial projection (which can ask 1.14 × u_max near the rim) would. ``pose`` must
  itself be in the workspace, which every pose this returns is. Pure and traceable;
  the dynamics model's rollout applies the same function, so plant and model agree.
  """
  dt = ws.control_dt
  asked, outside = _asked(ws, pose, u)
  start, want = pose[:2], asked[:2]
  r = ws.radius
  box = jnp.asarray(ws.u_max[:2], pose.dtype) * dt
  # The nearest point of disc ∩ box to a point of the box outside the disc lies on the
  # circle: where the radial projection lands, if that is in the box, or else where the
  # circle crosses one of the box's four edges (up to eight points).
  radial = want * (r / jnp.sqrt(jnp.sum(jnp.square(want)) + 1e-24))
  cands, valid = [radial], [jnp.ones((), bool)]
  for axis in (0, 1):
    for sign in (-1.0, 1.0):
      c = start[axis] + sign * box[axis]
      gap = r * r - c * c
      # A double where: the square root's gradient stays finite where the line misses.
      h = jnp.where(gap > 0, jnp.sqrt(jnp.where(gap > 0, gap, 1.0)), 0.0)
      for root in (-h, h):
        cands.append(jnp.stack([c, root] if axis == 0 else [root, c]))
        valid.append(gap >= 0)
  cands, valid = jnp.stack(cands), jnp.stack(valid)  # (9, 2), (9,)
  tol = 1e-6 * box + 1e-9
  valid = valid & jnp.all(jnp.abs(cands - start) <= box + tol, axis=-1)
  dist = jnp.where(valid, jnp.sum(jnp.square(cands - want), axis=-1), jnp.inf)
  nearest = cands[jnp.argmin(dist)]
  xy = jnp.where(outside & jnp.isfinite(jnp.min(dist)), nearest, want)
  xy = start + jnp.clip(xy - start, -box, box)  # exact bounds despite rounding
  theta = jnp.clip(asked[2], -ws.max_angle, ws.max_angle)
  nxt = jnp.concatenate([xy, theta[None]])
  moved = outside | (theta != asked[2])
  return nxt, (nxt - pose) / dt, moved


def _asked(ws: Workspace, pose: jax.Array, u: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(the pose (3,) that ``u`` clipped to ±u_max asks for, whether it leaves the disc ())."""
  step = jnp.asarray(ws.u_max, pose.dtype) * ws.control_dt
  asked = pose + jnp.clip(u * ws.control_dt, -step, step)
  return asked, jnp.sum(jnp.square(asked[:2])) > ws.radius * ws.radius


# The bounds project_command applies, in the order command_bounds reports them.
COMMAND_BOUNDS = ("disc", "theta_limit", "u_max_x", "u_max_y", "u_max_theta")


def command_bounds(ws: Workspace, pose: jax.Array, actions: jax.Array) -> jax.Array:
  """Which of :data:`COMMAND_BOUNDS` acts at each step of a plan: (T, 5) bool.

  ``actions`` (T, 3) applied one after another from ``pose`` (3,) through
  :func:`project_command`. ``disc``: the step would leave the workspace's disc and is
  projected back; ``theta_limit``: theta is clipped at ±``ws.max_angle``; ``u_max_*``: the
  command is at or beyond ±u_max on that axis. Where a bound acts, the projection's exact
  derivative loses the components it cuts off, which is what stalls a gradient solve.
  """
  u_max = jnp.asarray(ws.u_max, pose.dtype)

  def step(pose, u):
    nxt, _, _ = project_command(ws, pose, u)
    asked, outside = _asked(ws, pose, u)
    return nxt, jnp.concatenate([jnp.stack([outside, nxt[2] != asked[2]]),
                                 jnp.abs(u) >= u_max])
  return jax.lax.scan(step, pose, actions)[1]


def _check_action(u: Any) -> jax.Array:
  if not hasattr(u, "shape"):
    raise TypeError(f"action u={u!r} is a {type(u).__name__}: pass an array of shape (3,) "
                    "= [dx, dy, dtheta], e.g. jnp.asarray(u)")
  if u.shape != (3,):
    raise ValueError(f"action u of shape {u.shape}: expected (3,) = [dx, dy, dtheta]; "
                     "vmap over batches")
  if not jnp.issubdtype(u.dtype, jnp.floating):
    raise ValueError(f"action u of dtype {u.dtype}: expected a floating-point array")
  # Concrete actions only: inside a trace the step's own instability flag is the check.
  if not _traced(u) and not np.isfinite(np.asarray(u)).all():
    raise ValueError(f"action u={np.asarray(u).tolist()}: not finite (a NaN or inf would be "
                     "clipped to u_max or poison the state)")
  return u


class DLOEnv:
  """The rod scene with pure ``reset`` and ``step``. Its only state is a cache of the
  compiled programs that eager ``reset`` calls run (dropped when the env is pickled or
  copied)."""

  def __init__(self, cfg: SimConfig):
    cfg.validate()
    self.cfg = cfg
    self.mj_model = scene.build_model(cfg)
    self.model = mjx.put_model(self.mj_model)
    lo, hi, frac = scene.keypoint_weights(cfg)
    self._kp_lo, self._kp_hi, self._kp_frac = lo, hi, frac[:, None]
    self._seg_body = np.array(
        [mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, f"seg{i}")
         for i in range(cfg.n_capsules)])
    self._tip_site = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_SITE, "tip")
    # The end-effector's slide joints count from its body position at the straight rod's tip.
    self._ee_offset = np.array([cfg.length, 0.0, 0.0], np.float32)
    self._u_max = np.asarray(cfg.u_max, np.float32)
    self.workspace = Workspace.of(cfg)
    self._reset_programs = {}  # (forward, own model, its id) -> the jitted reset of eager calls

  # ----------------------------------------------------------------- parameters
  def with_params(self, stiffness: Optional[jax.Array] = None,
                  damping: Optional[jax.Array] = None,
                  model: Optional[mjx.Model] = None) -> mjx.Model:
    """Model with the rod's per-hinge bending stiffness (N m/rad) and/or damping replaced.

    Takes scalars. For a batch of rods, vmap over the parameters and build the model
    inside the mapped function, e.g.
    ``jax.vmap(lambda k: env.rollout(env.reset(m := env.with_params(k)), u, m))(ks)``:
    the rest of the model then stays a compile-time constant. Passing a batch of
    whole models through ``in_axes`` instead makes every model array a runtime input,
    which XLA cannot fold, and runs orders of magnitude slower on the CPU.
    """
    model = self.model if model is None else model
    n = self.cfg.n_capsules
    updates = {}
    for field, value in (("jnt_stiffness", stiffness), ("dof_damping", damping)):
      if value is None:
        continue
      value = jnp.asarray(value, float)
      if value.ndim != 0:
        raise ValueError(f"{field} of shape {value.shape}: expected a scalar; vmap over a "
                         "batch of them")
      if not _traced(value):
        v, name = float(value), ("stiffness" if field == "jnt_stiffness" else "damping")
        if not (math.isfinite(v) and (v > 0 if name == "stiffness" else v >= 0)):
          raise ValueError(f"{name}={v!r}: the hinge {name} must be finite and "
                           f"{'positive' if name == 'stiffness' else 'non-negative'}")
      # Only the rod's hinges change; the end-effector's joints stay free of both.
      updates[field] = getattr(model, field).at[:n].set(value)
    return model.replace(**updates)

  # ------------------------------------------------------------------ observe
  def capsule_ends(self, data: mjx.Data) -> jax.Array:
    """(n_capsules + 1, 2) positions of the capsule end points, clamp first."""
    return jnp.concatenate(
        [data.xpos[self._seg_body, :2], data.site_xpos[self._tip_site][None, :2]], axis=0)

  def keypoints_of(self, data: mjx.Data) -> jax.Array:
    return self._interpolate_keypoints(self.capsule_ends(data))

  def _interpolate_keypoints(self, ends: jax.Array) -> jax.Array:
    return (1.0 - self._kp_frac) * ends[self._kp_lo] + self._kp_frac * ends[self._kp_hi]

  def wrench_of(self, data: mjx.Data) -> jax.Array:
    # The sensor site sits at the origin with the world's orientation, so force and
    # torque are already world-frame, about the origin. MuJoCo's cfrc_int is the
    # wrench the parent (world) applies to the clamp's subtree, i.e. the clamp's
    # wrench on the rod.
    force, torque = data.sensordata[0:3], data.sensordata[3:6]
    return jnp.stack([force[0], force[1], torque[2]])

  def _observe(self, data, ee_pose, time, unstable, clipped, applied_u) -> State:
    keypoints = self.keypoints_of(data)
    wrench = self.wrench_of(data)
    weld_error = jnp.linalg.norm(data.site_xpos[self._tip_site, :2] - ee_pose[:2])
    finite = (jnp.isfinite(data.qpos).all() & jnp.isfinite(data.qvel).all()
              & jnp.isfinite(wrench).all())
    unstable = unstable | ~finite | ~(weld_error <= self.cfg.max_weld_error)
    return State(data=data, ee_pose=ee_pose, keypoints=keypoints, wrench=wrench, time=time,
                 unstable=unstable, ee_clipped=clipped, applied_u=applied_u)

  # ------------------------------------------------------------------ reset
  def reset(self, model: Optional[mjx.Model] = None, bend: Optional[jax.Array] = None, *,
            forward: bool = True) -> State:
    """Settled circular-arc state that turns by ``bend`` rad (default ``cfg.reset_bend``).

    A straight rod is not used: with the end-effector at full extension every
    motion but a rotation-free pull inward is unreachable, and a straight rod under
    compression cannot choose a buckling direction.

    Keypoints and wrench come from the arc's closed form: the wrench that holds an arc
    is a pure moment, -k * bend / n_capsules. (The sensor's first reading of the
    unforced arc is about 1% off and shows a spurious force, because the soft weld
    carries its full load only once it has stretched a little.) With ``forward=False``
    ``state.data`` holds only positions and velocities and its derived fields are
    filled by the next ``step``, whose first substep runs the forward dynamics anyway;
    the trajectory is identical. This keeps a second copy of the forward dynamics out
    of programs that reset and then roll out, which shortens their compile (data
    collection does this).

    Called outside a trace, the reset runs as one compiled program per ``forward``, with
    the env's own model as a compile-time constant and a given ``model`` as an argument
    (one program serves every model of the same shapes): run op by op, MJX's forward pass
    compiled each op on its own, about 30 s on a CPU for the test preset's first reset
    against 9 s. The eager result equals ``jax.jit(env.reset)()``'s, with every leaf
    committed to the device that eager ops run on (``jax.default_device`` applies).
    """
    bend = jnp.asarray(self.cfg.reset_bend if bend is None else bend, float)
    if not _traced(bend) and not (bend.ndim == 0 and np.isfinite(np.asarray(bend))):
      raise ValueError(f"bend={np.asarray(bend).tolist()}: expected one finite angle (rad)")
    if _traced((model, bend)):
      return self._reset(self.model if model is None else model, bend, forward)
    if model is None:  # the env's model stays a compile-time constant, as in a traced reset
      return _committed(self._eager_reset(forward, True)(bend))
    return _committed(self._eager_reset(forward, False)(model, bend))

  def _eager_reset(self, forward: bool, own_model: bool):
    # Keyed on the model object too: an env whose model was replaced compiles afresh.
    key = (bool(forward), own_model, id(self.model) if own_model else None)
    if key not in self._reset_programs:
      model = self.model
      self._reset_programs[key] = (
          jax.jit(lambda bend: self._reset(model, bend, forward)) if own_model
          else jax.jit(lambda model, bend: self._reset(model, bend, forward)))
    return self._reset_programs[key]

  def __getstate__(self) -> dict:
    return {**self.__dict__, "_reset_programs": {}}  # compiled programs do not pickle

  def __copy__(self) -> "DLOEnv":
    new = object.__new__(DLOEnv)
    new.__dict__.update(self.__getstate__())
    return new

  def _reset(self, model: mjx.Model, bend: jax.Array, forward: bool) -> State:
    cfg = self.cfg
    n = cfg.n_capsules
    rod = arc_qpos(cfg, bend)
    angles = rod[0] * jnp.arange(1, n + 1)
    steps = cfg.segment_length * jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)
    ends = jnp.concatenate([jnp.zeros((1, 2)), jnp.cumsum(steps, axis=0)])
    ee_pose = jnp.concatenate([ends[-1], bend[None]])
    data = mjx.make_data(model)
    qpos = data.qpos.at[:n].set(rod).at[n:].set(ee_pose - self._ee_offset)
    data = data.replace(qpos=qpos, ctrl=jnp.zeros_like(data.ctrl))
    if forward:
      data = mjx.forward(model, data)
    zero = jnp.zeros((), bool)
    wrench = jnp.stack([0.0, 0.0, -model.jnt_stiffness[0] * rod[0]])
    return State(data=data, ee_pose=ee_pose, keypoints=self._interpolate_keypoints(ends),
                 wrench=wrench, time=jnp.zeros((), float), unstable=zero, ee_clipped=zero,
                 applied_u=jnp.zeros(3, float))

  # ------------------------------------------------------------------ step
  def project_pose(self, pose: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Projects a pose onto the workspace; returns (pose, whether it moved)."""
    r_max = workspace_radius(self.cfg)
    radius = jnp.linalg.norm(pose[:2])
    scale = jnp.minimum(1.0, r_max / jnp.maximum(radius, 1e-12))
    theta = jnp.clip(pose[2], -self.cfg.max_ee_angle, self.cfg.max_ee_angle)
    projected = jnp.concatenate([pose[:2] * scale, theta[None]])
    return projected, (scale < 1.0) | (theta != pose[2])

  def step(self, state: State, u: jax.Array, model: Optional[mjx.Model] = None) -> State:
    """Advances one control step (cfg.control_dt) under the end-effector velocity ``u`` (3,)."""
    u = _check_action(u)
    model = self.model if model is None else model
    cfg = self.cfg
    target, applied_u, clipped = project_command(self.workspace, state.ee_pose,
                                                 u.astype(state.ee_pose.dtype))
    data = _substeps(model, state.data.replace(ctrl=applied_u), cfg.n_substeps)
    return self._observe(data, target, state.time + cfg.control_dt, state.unstable, clipped,
                         applied_u)

  def rollout(self, state: State, actions: jax.Array,
              model: Optional[mjx.Model] = None) -> tuple[State, State]:
    """Steps through ``actions`` (T, 3) in ``lax.scan``; returns (final state, per-step states).

    The per-step states carry no ``data`` (a full mjx.Data per step would cost memory);
    use their keypoints, wrench, ee_pose and flags.
    """
    def body(s, u):
      s = self.step(s, u, model)
      return s, s.replace(data=None)

    return jax.lax.scan(body, state, actions)

  # ------------------------------------------------------------------ settle
  def settle(self, state: State, n_steps: int, model: Optional[mjx.Model] = None,
             damping: Optional[float] = None, policy=None) -> tuple[State, jax.Array]:
    """Holds the end-effector still (or follows ``policy(state) -> u``) for ``n_steps``.

    Returns (state, settled) where ``settled`` means no keypoint moved more than
    ``cfg.settle_tol * cfg.control_dt`` metres during the last control step, i.e. its
    speed fell below ``cfg.settle_tol`` m/s. ``damping`` temporarily replaces the joint
    damping: the static equilibrium does not depend on it, so a near-critical value
    reaches it in a fraction of the time the paper's 4 s creep takes.
    """
    model = self.model if model is None else model
    if damping is not None:
      model = self.with_params(damping=damping, model=model)
    if policy is None:
      policy = lambda s: jnp.zeros(3, float)

    def body(carry, _):
      s, _ = carry
      nxt = self.step(s, policy(s), model)
      moved = jnp.max(jnp.linalg.norm(nxt.keypoints - s.keypoints, axis=-1))
      return (nxt, moved), None

    (state, moved), _ = jax.lax.scan(body, (state, jnp.asarray(jnp.inf, float)), None,
                                     length=n_steps)
    return state, moved <= self.cfg.settle_tol * self.cfg.control_dt

  def critical_damping(self) -> float:
    """Joint damping that critically damps a hinge's armature against its stiffness."""
    return 2.0 * math.sqrt(self.cfg.bending_stiffness * max(self.cfg.armature, 1e-9))

  def move_command(self, state: State, ee_pose: jax.Array) -> jax.Array:
    """Velocity (3,) toward ``ee_pose`` along the straight line in pose space.

    The fastest uniform scaling of the remaining displacement within u_max; zero
    once the end-effector has arrived.
    """
    u_max = jnp.asarray(self._u_max)
    dt = self.cfg.control_dt
    delta = ee_pose - state.ee_pose
    scale = jnp.minimum(1.0, jnp.min(u_max * dt / jnp.maximum(jnp.abs(delta), 1e-12)))
    return delta * scale / dt

  def equilibrium(self, ee_pose: Any, *, settle_steps: Optional[int] = None) -> State:
    """Settled state of this env's rod with the end-effector at ``ee_pose`` (3,) or (B, 3).

    The rod starts from the reset arc and the end-effector moves there along a
    straight line in pose space at u_max, then holds still. Both phases run with
    near-critical joint damping: the static equilibrium does not depend on damping,
    and the paper's value (a 4 s creep) would take ten times as long to settle. A
    planar elastica can have several equilibria for one end pose; this returns the
    one reached along that path. Raises WorkspaceError for an unreachable pose and
    SimulationError if the rod blows up or does not settle (see :meth:`settle`).
    """
    ee_pose = check_pose(self.cfg, ee_pose)
    flat = ee_pose.reshape(-1, 3)
    n_settle = self.cfg.equilibrium_settle_steps if settle_steps is None else settle_steps
    state, settled = self.equilibria(flat, settle_steps=n_settle)
    raise_if_unstable(state, "equilibrium")
    if not settled.all():
      bad = np.nonzero(~settled)[0][0]
      raise SimulationError(
          f"equilibrium for ee_pose {flat[bad].tolist()} did not settle within {n_settle} "
          f"control steps (keypoint speed above sim.settle_tol={self.cfg.settle_tol} m/s)")
    if ee_pose.ndim == 1:
      state = jax.tree_util.tree_map(lambda x: x[0], state)
    return state


  def equilibria(self, ee_poses: Any, *, settle_steps: Optional[int] = None
                 ) -> tuple[State, np.ndarray]:
    """:meth:`equilibrium` for a batch (B, 3) of poses that reports instead of raising.

    Returns (states, settled (B,) bool); an unstable one has ``state.unstable`` set.
    For sampling many shapes, where a few that do not settle are simply dropped.
    """
    flat = _check_poses(self.cfg, ee_poses)
    start = arc_tip_pose(self.cfg, self.cfg.reset_bend)
    n_move = int(travel_steps(start, flat, self.cfg).max()) + 1  # one more: arrive, then hold
    n_settle = self.cfg.equilibrium_settle_steps if settle_steps is None else settle_steps
    if int(n_settle) != n_settle or n_settle < 1:
      raise ValueError(f"settle_steps={settle_steps!r}: need a whole number of control steps >= 1")
    n_settle = int(n_settle)  # a scan's length: 10.0 would not do
    # Keyed on the model object too, as the eager reset is: a replaced model compiles afresh.
    state, settled = _equilibrium_fn(self, id(self.model), n_move + n_settle)(
        jnp.asarray(flat, float))
    return state, np.asarray(settled) & ~np.asarray(state.unstable)

  def static_equilibria(self, ee_poses: Any) -> tuple[State, np.ndarray]:
    """:meth:`equilibria` by the static map, no simulator: the rest shapes (B, 3) -> (states,
    ok (B,) bool) reached by the same straight path in pose space from the reset arc,
    followed by :func:`dlom_jax.sim.statics.follow_path` in as many steps as the gripper's
    travel takes. Not ok where a step did not converge (the path crosses a fold, where the
    simulated rod would snap to another branch) or the end is unstable. The states are at
    rest (zero velocity), like :meth:`state_from`'s; they match the simulator's settled
    ones to a fraction of a millimetre (tests/test_tasks.py). A state that is not ok has the
    requested pose; its other fields hold where the continuation stopped (finite or NaN)
    and are not an equilibrium: drop it.
    """
    from dlom_jax.sim import statics

    flat = _check_poses(self.cfg, ee_poses)
    start = arc_tip_pose(self.cfg, self.cfg.reset_bend)
    n_move = int(travel_steps(start, flat, self.cfg).max()) + 1
    cfg = self.cfg

    def fn(poses):
      bends = jnp.full(poses.shape[:1], cfg.reset_bend, poses.dtype)
      wrench, ok = statics.follow_path(cfg, bends, poses, n_move)
      shape = statics.static_chain(cfg, wrench)
      hinges = jnp.diff(shape.headings, axis=-1, prepend=jnp.zeros_like(shape.headings[..., :1]))
      ok = ok & jnp.isfinite(wrench).all(-1)
      ee_pose = jnp.where(ok[:, None], shape.ee_pose, poses)
      qpos = jnp.concatenate([hinges, ee_pose - self._ee_offset], axis=-1)
      states = jax.vmap(self.state_from)(qpos, jnp.zeros_like(qpos), ee_pose,
                                         shape.keypoints, wrench)
      return states, ok

    states, ok = jax.jit(fn)(jnp.asarray(flat, jnp.float32))
    return states, np.asarray(ok)

  def state_from(self, qpos: jax.Array, qvel: jax.Array, ee_pose: jax.Array,
                 keypoints: jax.Array, wrench: jax.Array) -> State:
    """Rebuilds a State from stored arrays (one state; vmap for a batch).

    Like ``reset(forward=False)``: ``data`` holds positions and velocities only and the
    next ``step`` fills the rest, so no forward pass (and no second copy of the forward
    dynamics) enters the program. Used to start episodes from saved equilibria.
    """
    # Shapes are static, so this costs nothing under jit or vmap; a wrong one would
    # otherwise broadcast or fail deep inside MJX.
    want = {"qpos": (self.model.nq,), "qvel": (self.model.nv,), "ee_pose": (3,),
            "keypoints": (self.cfg.n_keypoints, 2), "wrench": (3,)}
    for (name, shape), value in zip(want.items(), (qpos, qvel, ee_pose, keypoints, wrench)):
      if jnp.shape(value) != shape:
        raise ValueError(f"{name} of shape {jnp.shape(value)}: this rod's state has {shape} "
                         "(one state; vmap for a batch)")
    data = mjx.make_data(self.model)
    data = data.replace(qpos=jnp.asarray(qpos, float), qvel=jnp.asarray(qvel, float),
                        ctrl=jnp.zeros_like(data.ctrl))
    zero = jnp.zeros((), bool)
    return State(data=data, ee_pose=jnp.asarray(ee_pose, float),
                 keypoints=jnp.asarray(keypoints, float), wrench=jnp.asarray(wrench, float),
                 time=jnp.zeros((), float), unstable=zero, ee_clipped=zero,
                 applied_u=jnp.zeros(3, float))


def _traced(tree: Any) -> bool:
  """Whether any leaf of ``tree`` is a tracer (the call is inside jit, vmap, scan, ...)."""
  return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def _committed(state: State) -> State:
  """A state built eagerly, placed as a jitted step places its outputs: every leaf
  committed to one device, that of its committed leaves or else the one eager ops run on
  (``jax.default_device`` applies). Eager ops on constants leave some leaves uncommitted,
  and jit keys its compile on its inputs' placement, so a jitted step fed such a state
  and then its own output compiled twice. A committed state stays on its device: to use
  it on another, ``jax.device_put`` it there. Inside a trace the state is returned as it
  is (``jax.jit(env.reset)()`` returns some leaves uncommitted: step from ``reset()``)."""
  if _traced(state):
    return state
  leaves = jax.tree_util.tree_leaves(state)
  placed = next((x.sharding for x in leaves if getattr(x, "committed", False)), None)
  return jax.device_put(state, placed or next(iter(jnp.zeros(()).devices())))


def _integrate(model: mjx.Model, data: mjx.Data) -> mjx.Data:
  if int(model.opt.integrator) == int(mujoco.mjtIntegrator.mjINT_EULER):
    return mjx.euler(model, data)
  return mjx.implicit(model, data)


def _substeps(model: mjx.Model, data: mjx.Data, n: int) -> mjx.Data:
  """``n`` physics steps, then a forward pass so positions and sensors agree with qpos.

  Equivalent to ``n`` calls of ``mjx.step`` and one of ``mjx.forward``, but written as
  n + 1 forward passes with the integration skipped in the last, so the compiled program
  holds a single copy of the forward dynamics. MJX unrolls the 41-deep kinematic tree
  level by level, and every copy of it adds about a minute of GPU compile time.
  The deadbeat velocity servo moves the end-effector at the new ctrl from the first
  substep on, so it travels in a straight line over the control step.
  """
  if int(model.opt.integrator) == int(mujoco.mjtIntegrator.mjINT_RK4):
    # RK4 calls forward four times per step anyway.
    data, _ = jax.lax.scan(lambda d, _: (mjx.step(model, d), None), data, None, length=n)
    return mjx.forward(model, data)

  def body(d, i):
    d = mjx.forward(model, d)
    # i is the scan counter, never batched, so this stays a real branch under vmap.
    return jax.lax.cond(i < n, functools.partial(_integrate, model), lambda x: x, d), None

  data, _ = jax.lax.scan(body, data, jnp.arange(n + 1))
  return data


@functools.lru_cache(maxsize=32)
def _equilibrium_fn(env: DLOEnv, model_id: int, n_steps: int):
  del model_id  # a cache key only: env.model is read when the program is traced
  damping = env.critical_damping()

  def one(pose):
    return env.settle(env.reset(), n_steps, damping=damping,
                      policy=lambda s: env.move_command(s, pose))

  return jax.jit(jax.vmap(one))


def raise_if_unstable(state: State, where: str = "simulation") -> None:
  """Host-side check: raises SimulationError naming the unstable environments."""
  unstable = np.asarray(state.unstable)
  if unstable.any():
    idx = np.argwhere(unstable.reshape(-1)).reshape(-1)
    keypoints = np.asarray(state.keypoints).reshape(-1, *state.keypoints.shape[-2:])
    nonfinite = ~np.isfinite(keypoints[idx]).all(axis=(-1, -2))
    what = "non-finite values" if nonfinite.any() else "the weld to the end-effector tore"
    raise SimulationError(
        f"{where}: {idx.size} of {unstable.size} environment(s) became unstable "
        f"({what}); first at batch index {int(idx[0])}, "
        f"t={float(np.asarray(state.time).reshape(-1)[idx[0]]):.2f} s. Lower sim.timestep or "
        f"check that the commanded poses stay reachable.")
