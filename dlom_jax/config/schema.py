"""The configuration's schema: typed, frozen dataclasses, one section per pipeline stage.

Every field has a default (the paper's setting where the paper gives one) and each
section's ``validate`` raises :class:`ConfigError` naming the first impossible value.
Presets are in :mod:`dlom_jax.config.presets`, command-line overrides and the JSON round
trip in :mod:`dlom_jax.config.overrides`.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any

@dataclasses.dataclass(frozen=True)
class SimConfig:
  """Planar rod scene and control-step parameters (SI units)."""

  n_capsules: int = 40
  length: float = 1.0  # m
  diameter: float = 0.005  # m
  young_modulus: float = 1e7  # Pa; hinge stiffness k = E*I/l_seg, I = pi d^4 / 64
  joint_damping: float = 0.05  # N m s / rad, per hinge
  # Joint-space inertia added to every hinge (kg m^2). The capsules' own inertia
  # (~1e-7) is so small against the damping that the weld to the end-effector would
  # be far softer than the rod; armature makes the weld stiff while the inertial
  # transient (armature / damping = 20 ms) stays well inside one control step.
  armature: float = 1e-3
  density: float = 1000.0  # kg / m^3
  n_keypoints: int = 11
  control_dt: float = 0.1  # s
  # Physics step (s); control_dt must be a multiple. 10 ms keeps keypoints within
  # 0.07 mm and the wrench within 0.3% of a 0.1 ms reference (results/sim_study.json).
  timestep: float = 0.01
  integrator: str = "euler"  # "euler" | "implicitfast" | "rk4"
  implicit_damping: bool = True  # Euler's implicit joint damping (MuJoCo eulerdamp)
  u_max: tuple[float, float, float] = (0.05, 0.05, 0.2)  # m/s, m/s, rad/s
  # Weld to the end-effector: (timeconst, dampratio); timeconst >= 2 * timestep.
  weld_solref: tuple[float, float] = (0.02, 1.0)
  weld_solimp: tuple[float, float, float] = (0.99, 0.999, 0.001)
  solver: str = "newton"  # "newton" | "cg"
  # The only constraint is the weld (an equality), so the solver's cost is quadratic
  # and Newton stops after its first step (C MuJoCo gives identical results for 1 and
  # 4 iterations). iterations=1 with ls_iterations=4, which drops MJX's while_loop, and
  # sensor-free substeps together ran 60% slower on an H100 (results/bench_sim_run3.json).
  iterations: int = 4
  ls_iterations: int = 8
  # The end-effector may not come closer than this to full extension (fraction of
  # length): a fully stretched rod is singular and the weld would have to tear it.
  workspace_margin: float = 0.05
  max_ee_angle: float = math.pi  # |theta| limit of the end-effector (rad)
  # reset() starts from a settled circular arc that turns by this angle (rad): inside
  # the workspace, unlike the singular, fully stretched straight rod.
  reset_bend: float = math.pi / 2
  # "Settled" means no keypoint moves faster than this (m/s) over one control step.
  settle_tol: float = 1e-4
  equilibrium_settle_steps: int = 100  # control steps the equilibrium helper settles for
  # A keypoint farther than this from where it should be on the rod (m), or any
  # non-finite value, marks the simulation as unstable.
  max_weld_error: float = 0.02

  @property
  def segment_length(self) -> float:
    return self.length / self.n_capsules

  @property
  def bending_stiffness(self) -> float:
    """Per-hinge stiffness k = E I / l_seg (N m / rad)."""
    inertia = math.pi * self.diameter**4 / 64.0
    return self.young_modulus * inertia / self.segment_length

  @property
  def n_substeps(self) -> int:
    return int(round(self.control_dt / self.timestep))

  @property
  def relaxation_time(self) -> float:
    """Damping over stiffness: the creep time constant of every bending mode (s)."""
    return self.joint_damping / self.bending_stiffness

  def arc_reach(self, bend: float) -> float:
    """Distance (m) from the clamp of the grasped end of the settled arc that turns by
    ``bend`` rad: the discrete chain's chord, whose hinges share the turn (the reset)."""
    half = abs(bend) / (2 * self.n_capsules)
    if half == 0:
      return self.length
    return self.segment_length * abs(math.sin(abs(bend) / 2) / math.sin(half))

  def validate(self) -> None:
    """Raises ConfigError naming the first impossible value."""
    _walk_numbers(self, integers=False, where="sim.")  # also when validated alone (DLOEnv)
    _check(self.n_capsules >= 2, "sim.n_capsules", self.n_capsules, "need at least 2 capsules")
    _check(self.length > 0, "sim.length", self.length, "must be positive")
    _check(self.diameter > 0, "sim.diameter", self.diameter, "must be positive")
    _check(self.young_modulus > 0, "sim.young_modulus", self.young_modulus,
           "non-positive stiffness")
    _check(self.joint_damping >= 0, "sim.joint_damping", self.joint_damping,
           "must be non-negative")
    _check(self.armature >= 0, "sim.armature", self.armature, "must be non-negative")
    _check(self.density > 0, "sim.density", self.density, "must be positive")
    _check(2 <= self.n_keypoints <= self.n_capsules + 1, "sim.n_keypoints", self.n_keypoints,
           f"need 2..{self.n_capsules + 1} (at most one per capsule end)")
    _check(self.timestep > 0, "sim.timestep", self.timestep, "must be positive")
    _check(self.control_dt > 0, "sim.control_dt", self.control_dt, "must be positive")
    _check(abs(self.n_substeps * self.timestep - self.control_dt) < 1e-9 and self.n_substeps >= 1,
           "sim.timestep", self.timestep,
           f"control_dt={self.control_dt} must be a whole multiple of it")
    _check(self.integrator in ("euler", "implicitfast", "rk4"), "sim.integrator",
           self.integrator, "choose euler, implicitfast or rk4")
    _check(self.solver in ("newton", "cg"), "sim.solver", self.solver, "choose newton or cg")
    _check(len(self.u_max) == 3 and all(v > 0 for v in self.u_max), "sim.u_max", self.u_max,
           "need three positive limits [dx, dy, dtheta]")
    _check(0 <= self.workspace_margin < 1, "sim.workspace_margin", self.workspace_margin,
           "must lie in [0, 1)")
    _check(0 < self.max_ee_angle <= 2 * math.pi, "sim.max_ee_angle", self.max_ee_angle,
           "must lie in (0, 2 pi]")
    _check(self.settle_tol > 0, "sim.settle_tol", self.settle_tol, "must be positive")
    _check(self.weld_solref[0] >= 2 * self.timestep, "sim.weld_solref", self.weld_solref,
           f"timeconst must be >= 2 * timestep = {2 * self.timestep}")
    for name in ("iterations", "ls_iterations", "equilibrium_settle_steps"):
      _check(getattr(self, name) >= 1, f"sim.{name}", getattr(self, name), "must be positive")
    _check(self.max_weld_error > 0, "sim.max_weld_error", self.max_weld_error,
           "must be positive (m)")
    # reset() starts every episode there: it must be a pose the gripper may hold.
    _check(abs(self.reset_bend) <= self.max_ee_angle, "sim.reset_bend", self.reset_bend,
           f"the reset arc's end angle exceeds sim.max_ee_angle={self.max_ee_angle}")
    reach = self.arc_reach(self.reset_bend)
    _check(reach <= (1.0 - self.workspace_margin) * self.length, "sim.reset_bend",
           self.reset_bend, f"an arc this flat ends {reach:.4f} m from the clamp, beyond the "
           "workspace radius (1 - sim.workspace_margin) * sim.length")


@dataclasses.dataclass(frozen=True)
class DataConfig:
  """Random-destination data collection and the dataset's splits (see dlom_jax.data)."""

  n_trajectories: int = 3000
  n_steps: int = 150  # control steps per trajectory (T); T + 1 states are stored
  # Trajectories per compiled call and per file on disk: memory stays bounded by two chunks.
  chunk_trajectories: int = 1500
  split: tuple[float, float, float] = (0.8, 0.1, 0.1)  # train, val, test by trajectory
  split_seed: int = 0
  # Every trajectory starts from a settled circular arc turning by +-U(min, max) rad.
  # Arcs flatter than 0.4 pi reach beyond the workspace radius.
  reset_bend_min: float = 0.4 * math.pi
  reset_bend_max: float = math.pi
  # Destinations [x, y, theta] of the end-effector: distance from the clamp in
  # [radius_min, radius_max] * length, polar angle within +-polar_max of the rod's
  # clamped direction (+x), and tangent angle within +-angle_dev of 2 * polar angle,
  # which is the tangent of the circular arc through the same end point.
  dest_radius_min: float = 0.3
  dest_radius_max: float = 0.9
  dest_polar_max: float = math.pi / 2
  dest_angle_dev: float = math.pi / 3
  # Each destination is approached at speed_scale * the fastest speed within u_max,
  # speed_scale ~ U(speed_min, 1), plus Gaussian noise of action_noise * u_max.
  speed_min: float = 0.3
  action_noise: float = 0.1
  # A new destination is drawn on arrival (within these tolerances) or after timeout_steps.
  arrive_tol: float = 0.01  # m
  arrive_angle_tol: float = 0.05  # rad
  timeout_steps: int = 60
  # Above this clamp force (N) the policy backs off toward the clamp and draws a new
  # destination: the rod has gone taut (see dlom_jax.data.policy).
  force_limit: float = 0.5
  # Per-trajectory rod properties: multipliers of the nominal bending stiffness and
  # joint damping, log-uniform in [lo, hi]; (1, 1) keeps the nominal rod.
  stiffness_scale: tuple[float, float] = (1.0, 1.0)
  damping_scale: tuple[float, float] = (1.0, 1.0)

  def validate(self, sim: "SimConfig") -> None:
    _walk_numbers(self, integers=False, where="data.")
    _check(self.n_trajectories >= 1, "data.n_trajectories", self.n_trajectories,
           "need at least one trajectory")
    _check(self.n_steps >= 1, "data.n_steps", self.n_steps, "need at least one step")
    _check(self.chunk_trajectories >= 1, "data.chunk_trajectories", self.chunk_trajectories,
           "must be positive")
    _check(len(self.split) == 3 and all(f >= 0 for f in self.split)
           and abs(sum(self.split) - 1.0) < 1e-6, "data.split", self.split,
           "need three non-negative fractions (train, val, test) that sum to 1")
    _check(0 < self.reset_bend_min <= self.reset_bend_max <= sim.max_ee_angle,
           "data.reset_bend_max", self.reset_bend_max,
           f"need 0 < reset_bend_min={self.reset_bend_min} <= reset_bend_max <= "
           f"sim.max_ee_angle={sim.max_ee_angle}")
    # The flattest arc reaches farthest (bends up to 2 pi).
    chord = sim.arc_reach(self.reset_bend_min) / sim.length
    _check(chord <= 1.0 - sim.workspace_margin, "data.reset_bend_min", self.reset_bend_min,
           f"an arc this flat ends {chord:.5f} * length from the clamp, beyond the workspace "
           f"radius (1 - sim.workspace_margin) * length")
    _check(0 < self.dest_radius_min <= self.dest_radius_max <= 1.0 - sim.workspace_margin,
           "data.dest_radius_max", self.dest_radius_max,
           f"need 0 < dest_radius_min={self.dest_radius_min} <= dest_radius_max <= "
           f"1 - sim.workspace_margin = {1.0 - sim.workspace_margin}")
    _check(0 <= self.dest_polar_max <= math.pi, "data.dest_polar_max", self.dest_polar_max,
           "must lie in [0, pi]")
    _check(self.dest_angle_dev >= 0, "data.dest_angle_dev", self.dest_angle_dev,
           "must be non-negative")
    _check(0 < self.speed_min <= 1, "data.speed_min", self.speed_min, "must lie in (0, 1]")
    _check(self.action_noise >= 0, "data.action_noise", self.action_noise,
           "must be non-negative")
    _check(self.force_limit > 0, "data.force_limit", self.force_limit, "must be positive")
    _check(self.timeout_steps >= 1, "data.timeout_steps", self.timeout_steps, "must be positive")
    _check(self.arrive_tol > 0, "data.arrive_tol", self.arrive_tol, "must be positive (m)")
    _check(self.arrive_angle_tol > 0, "data.arrive_angle_tol", self.arrive_angle_tol,
           "must be positive (rad)")
    for name in ("stiffness_scale", "damping_scale"):
      lo_hi = getattr(self, name)
      _check(len(lo_hi) == 2 and 0 < lo_hi[0] <= lo_hi[1], f"data.{name}", lo_hi,
             "need two multipliers 0 < lo <= hi")


# The representation transformers (dlom_jax.models.representation).
REPRESENTATION_MODELS = ("p2ft", "f2pt", "vit_p2ft", "dit_f2pt")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """The shared training loop (dlom_jax.train): the paper's settings by default."""

  steps: int = 50_000
  batch_size: int = 128
  # Adam; the learning rate decays exponentially (linearly in log) from lr_init to
  # lr_final over the run.
  lr_init: float = 1e-3
  lr_final: float = 1e-6
  eval_every: int = 2_500  # steps between validation, checkpoint and metrics line
  val_samples: int = 16_384  # validation subset (fixed), to keep evaluation cheap
  seed: int = 0
  # Split every batch over all local devices (jax.sharding); the same steps, spread out.
  data_parallel: bool = False

  def validate(self, where: str) -> None:
    _check(self.steps >= 1, f"{where}.steps", self.steps, "must be positive")
    _check(self.batch_size >= 1, f"{where}.batch_size", self.batch_size, "must be positive")
    _check(0 < self.lr_final <= self.lr_init, f"{where}.lr_final", self.lr_final,
           f"need 0 < lr_final <= lr_init={self.lr_init}")
    _check(1 <= self.eval_every <= self.steps, f"{where}.eval_every", self.eval_every,
           f"need 1 <= eval_every <= steps={self.steps}")
    _check(self.val_samples >= 1, f"{where}.val_samples", self.val_samples,
           "need at least one validation sample (the best checkpoint is chosen on them)")


@dataclasses.dataclass(frozen=True)
class TransformersConfig:
  """P2FT / F2PT and the paper's ViT and DiT alternatives (dlom_jax.models.representation)."""

  p2ft_hidden: tuple[int, ...] = (64, 128, 128, 64, 16)
  f2pt_hidden: tuple[int, ...] = (16, 64, 128, 128, 64)
  models: tuple[str, ...] = ("p2ft", "f2pt", "vit_p2ft", "dit_f2pt")
  # The paper gives no sizes for its alternatives; these are small ViT/DiT settings.
  vit_dim: int = 64
  vit_depth: int = 4
  vit_heads: int = 4
  vit_mlp_dim: int = 128
  dit_dim: int = 64
  dit_depth: int = 4
  dit_heads: int = 4
  dit_mlp_dim: int = 128
  dit_steps: int = 100  # diffusion steps, each a network call when sampling
  bench_calls: int = 300  # single-sample timing: calls per model and device (median)
  bench_budget_s: float = 10.0  # but at most this long per model and device
  train: TrainConfig = TrainConfig()

  def validate(self) -> None:
    _check_models("transformers.models", self.models, REPRESENTATION_MODELS)
    for name in ("vit_dim", "vit_depth", "vit_heads", "vit_mlp_dim", "dit_dim", "dit_depth",
                 "dit_heads", "dit_mlp_dim", "dit_steps", "bench_calls"):
      _check(getattr(self, name) >= 1, f"transformers.{name}", getattr(self, name),
             "must be positive")
    for name in ("p2ft_hidden", "f2pt_hidden"):
      _check(len(getattr(self, name)) >= 1 and all(w >= 1 for w in getattr(self, name)),
             f"transformers.{name}", getattr(self, name),
             "need at least one hidden layer, each width positive")
    _check(self.vit_dim % self.vit_heads == 0, "transformers.vit_heads", self.vit_heads,
           f"must divide vit_dim={self.vit_dim}")
    _check(self.dit_dim % self.dit_heads == 0, "transformers.dit_heads", self.dit_heads,
           f"must divide dit_dim={self.dit_dim}")
    self.train.validate("transformers.train")


# The dynamics models (dlom_jax.models.dynamics): EA-PE-GAT and its four baselines.
DYNAMICS_MODELS = ("ea_pe_gat", "ea_gat", "pe_gat", "ga_net", "mlp")


@dataclasses.dataclass(frozen=True)
class DynamicsConfig:
  """EA-PE-GAT and its baselines; the paper's sizes by default."""

  models: tuple[str, ...] = DYNAMICS_MODELS
  history: int = 5  # H past states (the current one included) fed to the model
  # Edges join keypoints closer than this (m), both directions: about two neighbours on
  # each side along the rod (keypoints are 0.1 m apart), more where it curls back.
  radius: float = 0.25
  # The explicit action encoder moves the grasped node and this many neighbours along
  # the rod rigidly with the end-effector.
  rigid_neighbours: int = 1
  latent: int = 128
  gru_layers: int = 2
  mlp_layers: int = 3  # hidden layers of f_L, f_D and EA-GAT's extractor, each `latent` wide
  transformer_depth: int = 6
  transformer_heads: int = 12
  # 128 is not divisible by 12 heads: each head is 16 wide (192 query/key/value
  # features), projected back to 128.
  transformer_head_dim: int = 16
  transformer_mlp_dim: int = 512
  mlp_hidden: tuple[int, ...] = (64, 128, 128, 128, 64)  # the MLP baseline
  # Gaussian noise on the input keypoints, as a fraction of the typical one-step
  # keypoint displacement; the target still points at the true next state.
  noise: float = 0.05
  eval_horizon: int = 20  # prediction steps of the multi-step evaluation
  bench_calls: int = 200
  train: TrainConfig = TrainConfig()

  def validate(self) -> None:
    _check_models("dynamics.models", self.models, DYNAMICS_MODELS)
    _check(self.history >= 2, "dynamics.history", self.history, "need at least 2 states")
    _check(self.rigid_neighbours >= 0, "dynamics.rigid_neighbours", self.rigid_neighbours,
           "must be >= 0 (0: the explicit action encoder moves the grasped node alone)")
    _check(self.radius > 0, "dynamics.radius", self.radius, "must be positive")
    _check(self.eval_horizon >= 1, "dynamics.eval_horizon", self.eval_horizon, "must be positive")
    for name in ("latent", "gru_layers", "mlp_layers", "transformer_depth", "transformer_heads",
                 "transformer_head_dim", "transformer_mlp_dim", "bench_calls"):
      _check(getattr(self, name) >= 1, f"dynamics.{name}", getattr(self, name),
             "must be positive")
    _check(len(self.mlp_hidden) >= 1 and all(w >= 1 for w in self.mlp_hidden),
           "dynamics.mlp_hidden", self.mlp_hidden,
           "need at least one hidden layer, each width positive")
    _check(self.noise >= 0, "dynamics.noise", self.noise, "must be >= 0")
    self.train.validate("dynamics.train")


# hybrid_anchored is ours: the hybrid strategy with the planner's end-point correction.
STRATEGIES = ("hybrid", "p_mpc", "hybrid_anchored")
# Also selectable, not run by default (see dlom_jax.control.strategies): p_mpc_short,
# position-only MPC over Hybrid's per-waypoint horizon (started again when it runs out);
# hybrid_static, Hybrid with P2FT/F2PT trained on static equilibria; hybrid_exact, Hybrid
# planning with the exact static map (an oracle), and hybrid_exact_linear, the same
# without the planner's feasibility repair; hybrid_static_fallback, hybrid_static that runs
# position-only MPC over p_mpc_horizon instead of a force-space path on which the exact map
# finds an infeasible wrench.
STRATEGY_NAMES = STRATEGIES + ("p_mpc_short", "hybrid_static", "hybrid_exact",
                               "hybrid_exact_linear", "hybrid_static_fallback")
# dlom_jax.control.mpc.OPTIMIZERS (kept here so that the config imports no JAX code).
# dlom_jax.models.dynamics.PROJECTION_GRADIENTS, likewise.
PROJECTION_GRADIENTS = ("exact", "straight_through")
OPTIMIZER_NAMES = ("sgd", "adam", "momentum", "adam_carried", "momentum_carried",
                   "levenberg_marquardt", "mppi")


@dataclasses.dataclass(frozen=True)
class TasksConfig:
  """The shape-control task suite (dlom_jax.control.tasks), drawn from a seed."""

  seed: int = 0
  pool: int = 64  # poses drawn, each with a neighbour: 2 x pool equilibria to pair up
  n_large: int = 8  # the paper's suite: 8 large and 2 small deformations
  n_small: int = 2
  n_extended: int = 100  # the extended suite, for statistics
  extended_small_fraction: float = 0.2
  large_min_rmse: float = 0.15  # m, keypoint RMSE between start and target
  small_min_rmse: float = 0.015
  small_max_rmse: float = 0.05
  small_move: tuple[float, float, float] = (0.04, 0.04, 0.15)  # m, m, rad: neighbour poses
  # Feasible in the episode: moving the gripper straight from the start pose to the
  # target's at u_max takes at most this many control steps (0: no limit). Half of the
  # paper's 200 leaves the rest for the rod's path. Without it, 19 of the 110 tasks first
  # drawn for the paper preset needed more than 200 steps of gripper travel alone.
  max_travel_steps: int = 100
  # How the pool's equilibria are found: "mjx", by settling the simulator along the path
  # from the reset arc to each pose (DLOEnv.equilibria); "exact", by the static map's
  # continuation along the same path (DLOEnv.static_equilibria), which agrees with it to
  # a fraction of a millimetre, drops the poses whose path crosses a fold, and takes seconds on a
  # CPU where settling takes minutes.
  source: str = "mjx"

  def validate(self) -> None:
    _check(self.pool >= 2, "control.tasks.pool", self.pool, "need at least 2 equilibria")
    # A negative count would slice the pairs from the end and pick other tasks silently.
    for name in ("n_large", "n_small", "n_extended"):
      _check(getattr(self, name) >= 0, f"control.tasks.{name}", getattr(self, name),
             "a number of tasks: must be >= 0")
    _check(self.source in ("mjx", "exact"), "control.tasks.source", self.source,
           "choose mjx or exact")
    _check(0 < self.small_min_rmse <= self.small_max_rmse < self.large_min_rmse,
           "control.tasks.small_max_rmse", self.small_max_rmse,
           "need 0 < small_min_rmse <= small_max_rmse < large_min_rmse")
    _check(0.0 <= self.extended_small_fraction <= 1.0, "control.tasks.extended_small_fraction",
           self.extended_small_fraction, "must lie in [0, 1]")
    _check(self.max_travel_steps >= 0, "control.tasks.max_travel_steps", self.max_travel_steps,
           "must be >= 0 (0: no limit)")


# dlom_jax.control.perturbations.MAX_DELAY (kept here so that the config imports no JAX code).
MAX_DELAY = 2
# How the controller fills a missing keypoint (control.perturb.estimate); see
# dlom_jax.control.perturbations.fill_missing: hold the last value, vision alone, the
# exact static shape at the measured wrench, or the learned F2PT's shape at it.
ESTIMATES = ("hold", "interpolate", "force", "f2pt")


@dataclasses.dataclass(frozen=True)
class PerturbConfig:
  """Sensing and model mismatch in the closed loop (dlom_jax.control.perturbations).

  Off by default: with every level 0 and both scales 1 the closed loop is today's. The
  controller measures through the perturbations; the episode's outputs (RMSE, keypoints)
  stay the plant's true ones.
  """

  # Gaussian noise on each measured keypoint coordinate (mm, standard deviation per axis).
  keypoint_sigma_mm: float = 0.0
  # Each keypoint is missing from a measurement with this probability, independently per
  # keypoint and control step. A missing keypoint is filled by `estimate` (below).
  dropout: float = 0.0
  # A contiguous run of occlusion_length keypoints, the first at index occlusion_start
  # (0: the clamped end), is missing from every measurement of the episode.
  occlusion_start: int = 0
  occlusion_length: int = 0
  # On the measured clamp wrench [Fx, Fy, Mz] (N, N, N m): Gaussian noise (standard
  # deviations) and a constant bias.
  wrench_sigma: tuple[float, float, float] = (0.0, 0.0, 0.0)
  wrench_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
  # Actuation delay: a command is executed this many control steps after it was computed.
  delay: int = 0
  # The plant's rod: multipliers of its bending stiffness and joint damping (the test rod);
  # the controller's learned models stay those of the training rod.
  stiffness_scale: float = 1.0
  damping_scale: float = 1.0
  seed: int = 0  # the noise and dropout draws; each task folds in its index
  # What the controller sees where a keypoint is missing: "hold", its last measured value;
  # "interpolate", the visible keypoints alone (linear along the rod between the nearest
  # visible ones, the last one held past the end); "force", the static shape at the
  # measured wrench (the training rod's exact static map) moved to agree with the visible
  # keypoints: shape from force and partial vision.
  estimate: str = "hold"

  @property
  def active(self) -> bool:
    """Whether any perturbation is on (the seed alone changes nothing, nor does the
    estimate while no keypoint goes missing)."""
    return dataclasses.replace(self, seed=0, estimate="hold") != PerturbConfig()

  def validate(self, n_keypoints: int | None = None, where: str = "control.perturb") -> None:
    """Raises ConfigError naming the first impossible value; with ``n_keypoints`` (the
    rod's sim.n_keypoints) the occlusion must also fit on the rod."""
    finite = lambda v: isinstance(v, numbers.Real) and math.isfinite(v)
    _check(finite(self.keypoint_sigma_mm) and self.keypoint_sigma_mm >= 0,
           f"{where}.keypoint_sigma_mm", self.keypoint_sigma_mm, "must be finite and >= 0")
    _check(finite(self.dropout) and 0 <= self.dropout <= 1, f"{where}.dropout", self.dropout,
           "a probability: must lie in [0, 1]")
    _check(self.occlusion_length >= 0, f"{where}.occlusion_length", self.occlusion_length,
           "must be >= 0 (0: no occlusion)")
    _check(self.occlusion_start >= 0, f"{where}.occlusion_start", self.occlusion_start,
           "must be >= 0 (0: the clamped end's keypoint)")
    if n_keypoints is not None:
      _check(self.occlusion_length <= n_keypoints, f"{where}.occlusion_length",
             self.occlusion_length, f"longer than the rod's sim.n_keypoints={n_keypoints}")
      _check(self.occlusion_start + self.occlusion_length <= n_keypoints,
             f"{where}.occlusion_start", self.occlusion_start,
             f"with occlusion_length={self.occlusion_length} the occlusion runs past the last "
             f"keypoint (index {n_keypoints - 1}; sim.n_keypoints={n_keypoints})")
    for name in ("wrench_sigma", "wrench_bias"):
      v = getattr(self, name)
      _check(len(v) == 3 and all(finite(x) for x in v), f"{where}.{name}", v,
             "need three finite values [Fx, Fy, Mz] (N, N, N m)")
    _check(all(x >= 0 for x in self.wrench_sigma), f"{where}.wrench_sigma", self.wrench_sigma,
           "standard deviations: each must be >= 0")
    _check(isinstance(self.delay, int) and 0 <= self.delay <= MAX_DELAY, f"{where}.delay",
           self.delay, f"control steps: must be one of 0..{MAX_DELAY}")
    for name in ("stiffness_scale", "damping_scale"):
      v = getattr(self, name)
      _check(finite(v) and v > 0, f"{where}.{name}", v, "a multiplier: must be finite and > 0")
    _check(self.estimate in ESTIMATES, f"{where}.estimate", self.estimate,
           f"choose one of {ESTIMATES}")


@dataclasses.dataclass(frozen=True)
class SolverStudyConfig:
  """experiments.mpc_solvers: MPC solvers at several step budgets on the same tasks, each
  point's success set against its latency (dlom_jax.control.solver_study)."""

  # Grid points "optimizer:value@budget" (value: the learning rate, LM's starting damping
  # or MPPI's noise; budget: iterations per control step), run in this order; a run cut
  # off resumes at the first unfinished one. One compiled program serves them all.
  grid: tuple[str, ...] = ("adam:0.01@1", "adam:0.01@2", "adam:0.01@4",
                           "levenberg_marquardt:0.001@1", "levenberg_marquardt:0.001@2",
                           "mppi:0.3@1", "mppi:0.3@2")
  strategies: tuple[str, ...] = ("p_mpc_short", "hybrid_static")
  suites: tuple[str, ...] = ("paper", "extended")
  large_only: bool = False  # run only the suites' large tasks (their small ones are skipped)
  latency_batch_sizes: tuple[int, ...] = (1,)  # solve latency per point, at these batches
  # One task's solve at these horizons, in the closed loop's full plan buffer and in one cut
  # to the horizon: the cost of a rollout that does not shrink with the horizon.
  latency_horizons: tuple[int, ...] = ()
  latency_calls: int = 20
  # Skip a point whose episodes would take longer than this (s), estimated from its solve
  # latency at the study's batch; it is recorded as skipped with the estimate. 0: run all.
  max_point_s: float = 0.0
  # The grid points this call may run (empty: all of them): the others are read back if
  # an earlier call finished them, else listed as not run, so a study too long for one
  # time-limited call is run a few points per call, in any order.
  run_points: tuple[str, ...] = ()

  def validate(self) -> None:
    _check(set(self.run_points) <= set(self.grid), "control.study.run_points", self.run_points,
           f"must name points of control.study.grid {self.grid}")
    _check(len(self.grid) >= 1 and len(set(self.grid)) == len(self.grid), "control.study.grid",
           self.grid, "need at least one point, each once")
    for point in self.grid:
      solver, _, budget = point.partition("@")
      try:
        ok = is_solver(solver) and int(budget) >= 1
      except ValueError:
        ok = False
      _check(ok, "control.study.grid", self.grid,
             f"{point!r}: write optimizer:value@budget with an optimizer of {OPTIMIZER_NAMES}, "
             "a finite positive value and a budget >= 1, e.g. adam:0.01@2")
    for s in self.strategies:
      _check(s in STRATEGY_NAMES, "control.study.strategies",
             self.strategies, f"{s!r} is not one of {STRATEGY_NAMES}")
    _check(len(self.strategies) >= 1 and len(set(self.strategies)) == len(self.strategies),
           "control.study.strategies", self.strategies, "need at least one, each once")
    _check(len(self.suites) > 0 and len(set(self.suites)) == len(self.suites)
           and set(self.suites) <= {"paper", "extended"}, "control.study.suites", self.suites,
           "must name paper and/or extended, each once")
    _check(len(self.latency_batch_sizes) >= 1 and all(b >= 1 for b in self.latency_batch_sizes),
           "control.study.latency_batch_sizes", self.latency_batch_sizes,
           "need at least one batch size, each >= 1")
    _check(all(h >= 1 for h in self.latency_horizons), "control.study.latency_horizons",
           self.latency_horizons, "each must be >= 1")
    _check(self.latency_calls >= 1, "control.study.latency_calls", self.latency_calls,
           "must be positive")
    _check(self.max_point_s >= 0, "control.study.max_point_s", self.max_point_s,
           "must be >= 0 (0: run every point)")


# experiments.robustness: the perturbations a level may name (dlom_jax.control.robustness).
PERTURBATION_NAMES = ("keypoint_noise_mm", "dropout", "occluded_keypoints", "delay",
                      "stiffness_scale", "damping_scale", "wrench_noise")


def is_solver(text: str) -> bool:
  """Whether ``text`` is ``optimizer:value``: an optimizer of OPTIMIZER_NAMES and a finite
  number above 0 (its learning rate, MPPI's temperature, LM's damping)."""
  name, _, value = text.partition(":")
  try:
    number = float(value)
  except ValueError:
    return False
  return name in OPTIMIZER_NAMES and math.isfinite(number) and number > 0


def _check_solver_and_suites(section: str, solver: str, suites: tuple[str, ...]) -> None:
  """A study's one ``optimizer:value`` solver and its task suites."""
  _check(is_solver(solver), f"{section}.solver", solver,
         f"write optimizer:value with an optimizer of {OPTIMIZER_NAMES}, e.g. adam:0.01")
  _check(len(suites) > 0 and len(set(suites)) == len(suites)
         and set(suites) <= {"paper", "extended"}, f"{section}.suites", suites,
         "must name paper and/or extended, each once")


@dataclasses.dataclass(frozen=True)
class RobustnessConfig:
  """experiments.robustness: every strategy under every perturbation level, one program
  (dlom_jax.control.robustness)."""

  # "NAME=VALUE[/ESTIMATE]" (NAME of PERTURBATION_NAMES; ESTIMATE of ESTIMATES, how missing
  # keypoints are filled, default hold) or "none", the unperturbed reference. The occlusion
  # runs with the fill from the visible keypoints alone (interpolate) beside the two from
  # the wrench, which is the comparison that says what the force adds. With the two
  # strategies on the 80 extended large tasks: 1,120 episodes in one program, the soak.
  levels: tuple[str, ...] = ("none", "keypoint_noise_mm=5",
                             "occluded_keypoints=3/interpolate", "occluded_keypoints=3/force",
                             "occluded_keypoints=3/f2pt", "stiffness_scale=0.5",
                             "stiffness_scale=2")
  strategies: tuple[str, ...] = ("p_mpc_short", "hybrid_static")
  solver: str = "adam:0.01"  # "optimizer:value", every setting's
  suites: tuple[str, ...] = ("extended",)
  large_only: bool = True  # run only the suites' large tasks
  seed: int = 0  # of the noise and dropout draws
  # A PPO run's directory (its checkpoints/, e.g. WORKDIR/control/ppo of train_ppo): its
  # newest policy joins the curves as the strategy "rl". Empty: the MPC strategies alone.
  ppo: str = ""

  def validate(self) -> None:
    _check(len(self.levels) >= 1 and len(set(self.levels)) == len(self.levels),
           "control.robustness.levels", self.levels, "need at least one level, each once")
    for text in self.levels:
      body, _, estimate = text.partition("/")
      name, eq, value = body.partition("=")
      try:
        ok = (body == "none" or (name in PERTURBATION_NAMES and eq and float(value) >= 0 and (
            name not in ("occluded_keypoints", "delay") or float(value).is_integer()))) and (
            estimate in ("",) + ESTIMATES)
      except ValueError:
        ok = False
      _check(ok, "control.robustness.levels", self.levels,
             f"{text!r}: write none or NAME=VALUE[/ESTIMATE] with NAME of {PERTURBATION_NAMES}, "
             f"VALUE >= 0 (whole for occluded_keypoints and delay) and ESTIMATE of "
             f"{ESTIMATES}")
    for s in self.strategies:
      _check(s in STRATEGY_NAMES, "control.robustness.strategies", self.strategies,
             f"{s!r} is not one of {STRATEGY_NAMES}")
    # With a PPO run named, the MPC strategies may be left out: the policy's curves alone.
    _check((len(self.strategies) >= 1 or self.ppo)
           and len(set(self.strategies)) == len(self.strategies),
           "control.robustness.strategies", self.strategies,
           "need at least one, each once (none only with control.robustness.ppo)")
    _check_solver_and_suites("control.robustness", self.solver, self.suites)


@dataclasses.dataclass(frozen=True)
class HandoverConfig:
  """experiments.handover: a learned policy drives the rod for the first ``steps`` control
  steps, then an MPC strategy finishes the episode from where the policy left it
  (dlom_jax.control.handover)."""

  # Control steps the policy drives; the MPC has control.n_steps - steps, which
  # control.segment_steps must divide (the handover run refuses it otherwise). 100 of
  # 200: on Table I's ten tasks (the paper suite) the committed policy is within 38 mm of
  # the target by step 100 on all but one.
  steps: int = 100
  strategy: str = "p_mpc_short"  # the MPC strategy that finishes (config.STRATEGY_NAMES)
  solver: str = "adam:0.01"  # "optimizer:value" of that strategy
  suites: tuple[str, ...] = ("paper", "extended")
  large_only: bool = False  # run only the suites' large tasks
  # Also run the policy alone and the MPC strategy alone over the whole episode, on the
  # same tasks in the same run: the comparison that says what the handover adds.
  baselines: bool = True

  def validate(self) -> None:
    # How steps fits control.n_steps and segment_steps is checked by the handover run
    # itself (dlom_jax.control.handover.handover_programs), so that other experiments'
    # episode lengths are not bound by it.
    _check(self.steps >= 1, "control.handover.steps", self.steps, "must be positive")
    _check(self.strategy in STRATEGY_NAMES, "control.handover.strategy", self.strategy,
           f"choose one of {STRATEGY_NAMES}")
    _check_solver_and_suites("control.handover", self.solver, self.suites)


@dataclasses.dataclass(frozen=True)
class ControlConfig:
  """Gradient MPC, the hybrid strategy and the shape-control benchmark (dlom_jax.control)."""

  strategies: tuple[str, ...] = STRATEGIES
  # The task suites the benchmark runs, of the task file's: "paper" alone is Table I's ten
  # tasks, a tenth of the episodes.
  suites: tuple[str, ...] = ("paper", "extended")
  n_steps: int = 200  # control steps per episode (the paper's RL step limit)
  success_tol: float = 0.01  # m, final keypoint RMSE of a success
  success_hold_steps: int = 25  # a held success stays below success_tol this many last steps
  # Hybrid: waypoints planned in force space, each with a time limit that is also the
  # MPC's (shrinking) horizon; it moves on once within switch_tol of the waypoint.
  n_waypoints: int = 4
  steps_per_waypoint: int = 50
  switch_tol: float = 0.03  # m
  p_mpc_horizon: int = 200  # position-only MPC: the target alone, one long horizon
  # Algorithm 1's solver. The paper gives neither N nor the learning rate. One control
  # step costs N x horizon model steps forward and backward (about 1.6 ms each for one
  # task on an H100), so N is kept small; the warm start carries the optimisation on
  # from one control step to the next.
  # For levenberg_marquardt learning_rate is the starting damping, for mppi the sampling
  # noise (times u_max), and grad_steps counts their iterations (dlom_jax.control.mpc).
  learning_rate: float = 0.1
  grad_steps: int = 2
  optimizer: str = "sgd"
  # Run every strategy under each of these "optimizer:learning_rate" solvers, in one
  # program (e.g. sgd:0.1,adam:0.01); empty: optimizer and learning_rate alone. The first
  # keeps the strategies' names, the others label them <strategy>@<solver>.
  solvers: tuple[str, ...] = ()
  # Tension guard (N; 0: off): while the clamp's force exceeds it, the closed loop drops the
  # command's translation away from the clamp (closed_loop.tension_guard), so an MPC that
  # pulls the rod taut cannot tear its weld. Off by default, from the paper-scale data
  # (docs/control.md): on p_mpc_short under every default perturbation it changed no
  # outcome and lowered the largest clamp force (results/robustness_tension_guard_levels.json),
  # no unguarded robustness episode tore (results/robustness*.json), and it is unmeasured
  # on Hybrid and on Table I (control.max_tension_sweep=1 runs both in one program).
  max_tension: float = 0.0
  # More tension guards (N) to run every setting under, in the same program: each setting
  # runs again as <label>@max_tension=<N> (e.g. (1.0,): Table I with and without the
  # guard, on one compiled loop, one card and the same tasks). The guard is a traced
  # setting (closed_loop.Hyper.max_tension), so these cost no compile. Read by the
  # benchmark (experiments.shape_control) and the sweep; the robustness run and the solver
  # study take one guard and refuse it.
  max_tension_sweep: tuple[float, ...] = ()
  # Hold on the target (m; 0: off): while the measured shape error to the target is below
  # it, the closed loop commands zero instead of the MPC's action. The MPC's cost asks to
  # reach the target, not to stay there, so it keeps moving a rod that has arrived
  # (closed_loop.Hyper.hold_tol). Off by default, as the paper's Algorithm 1 has no hold.
  hold_tol: float = 0.0
  # The MPC solve's rollout inside the episodes: remat recomputes each step's activations
  # in the backward pass (memory stays flat in tasks x horizon, as batched suites need);
  # off keeps them, the faster form for one task or a few. unroll unrolls the rollout's
  # lax.scan that many steps (fewer loop iterations per solve, a longer compile).
  remat: bool = True
  unroll: int = 1
  # The derivative the MPC's model rollout takes through the workspace projection of its
  # commands (dlom_jax.models.dynamics.PROJECTION_GRADIENTS): "exact" is zero for whatever
  # the projection clips, so a solve whose intermediate plan reaches theta = ±max_angle or
  # the rim gets no signal back from it; "straight_through" passes the unprojected
  # pose's derivative, with the same prediction (docs/control.md).
  projection_gradient: str = "exact"
  # experiments.shape_control runs one program per MPC horizon, so that Hybrid's short
  # horizon does not pay for P-MPC's long one; true runs every strategy in one program over
  # the longest, one compile instead of several (on a CPU the compiles are the larger cost).
  one_program: bool = False
  # Control steps per call of the compiled closed loop; the run saves its state after
  # each, so a long benchmark can stop (a time limit) and resume. Must divide n_steps.
  segment_steps: int = 25
  # A step changes the shape abruptly when a keypoint moves more than this many times
  # the most a rigid motion of the end-effector's command could move it (see metrics).
  abrupt_factor: float = 3.0
  # The hyperparameter grid of experiments.sweep_mpc (every combination, one program).
  sweep_learning_rates: tuple[float, ...] = (0.03, 0.1, 0.3)
  sweep_grad_steps: tuple[int, ...] = (2, 5)
  sweep_waypoints: tuple[int, ...] = (1, 2, 4)
  sweep_switch_tols: tuple[float, ...] = (0.02, 0.03)
  sweep_horizons: tuple[int, ...] = (50, 100)
  sweep_suite: str = "paper"
  bench_batch_sizes: tuple[int, ...] = (1, 1000)  # MPC control-step latency
  bench_strategies: tuple[str, ...] = ("hybrid",)  # whose solve is timed
  bench_calls: int = 20
  bench_unrolls: tuple[int, ...] = (1,)  # lax.scan unrolls of the rollout timed at batch 1
  tasks: TasksConfig = TasksConfig()
  perturb: PerturbConfig = PerturbConfig()
  study: SolverStudyConfig = SolverStudyConfig()
  robustness: RobustnessConfig = RobustnessConfig()
  handover: HandoverConfig = HandoverConfig()

  def validate(self) -> None:
    for s in self.strategies:
      _check(s in STRATEGY_NAMES, "control.strategies", self.strategies,
             f"{s!r} is not one of {STRATEGY_NAMES}")
    _check(len(self.strategies) >= 1 and len(set(self.strategies)) == len(self.strategies),
           "control.strategies", self.strategies, "need at least one strategy, each once")
    _check(self.success_tol > 0, "control.success_tol", self.success_tol, "must be positive (m)")
    _check(self.switch_tol >= 0, "control.switch_tol", self.switch_tol, "must be >= 0 (m)")
    _check(self.abrupt_factor > 0, "control.abrupt_factor", self.abrupt_factor,
           "must be positive")
    _check(self.bench_calls >= 1, "control.bench_calls", self.bench_calls, "must be positive")
    _check(len(self.suites) > 0 and len(set(self.suites)) == len(self.suites)
           and set(self.suites) <= {"paper", "extended"}, "control.suites", self.suites,
           "must name paper and/or extended, each once")
    _check(self.n_steps >= 1, "control.n_steps", self.n_steps, "must be positive")
    _check(1 <= self.success_hold_steps <= self.n_steps, "control.success_hold_steps",
           self.success_hold_steps, f"need 1 <= success_hold_steps <= n_steps={self.n_steps}")
    _check(self.n_waypoints >= 1, "control.n_waypoints", self.n_waypoints, "must be positive")
    for name in ("steps_per_waypoint", "p_mpc_horizon", "grad_steps"):
      _check(getattr(self, name) >= 1, f"control.{name}", getattr(self, name), "must be positive")
    _check(self.segment_steps >= 1 and self.n_steps % self.segment_steps == 0,
           "control.segment_steps", self.segment_steps, f"must divide n_steps={self.n_steps}")
    _check(len(self.bench_batch_sizes) >= 1 and all(b >= 1 for b in self.bench_batch_sizes),
           "control.bench_batch_sizes", self.bench_batch_sizes,
           "need at least one batch size, each >= 1")
    _check(all(k >= 1 for k in self.bench_unrolls), "control.bench_unrolls", self.bench_unrolls,
           "must be positive")
    _check(self.unroll >= 1, "control.unroll", self.unroll, "must be positive")
    _check(self.projection_gradient in PROJECTION_GRADIENTS, "control.projection_gradient",
           self.projection_gradient, f"choose one of {PROJECTION_GRADIENTS}")
    _check(self.learning_rate > 0, "control.learning_rate", self.learning_rate, "must be positive")
    _check(self.max_tension >= 0, "control.max_tension", self.max_tension,
           "must be >= 0 (0 turns the tension guard off)")
    _check(self.hold_tol >= 0, "control.hold_tol", self.hold_tol, ">= 0 (m; 0: no hold)")
    _check(all(t >= 0 for t in self.max_tension_sweep)
           and len(set(self.max_tension_sweep)) == len(self.max_tension_sweep)
           and self.max_tension not in self.max_tension_sweep, "control.max_tension_sweep",
           self.max_tension_sweep, f"each >= 0, once, and not control.max_tension "
           f"({self.max_tension:g}), which every setting already runs under")
    _check(self.optimizer in OPTIMIZER_NAMES, "control.optimizer", self.optimizer,
           f"choose one of {OPTIMIZER_NAMES}")
    for solver in self.solvers:
      _check(is_solver(solver), "control.solvers", self.solvers,
             f"{solver!r}: write optimizer:learning_rate with an optimizer of {OPTIMIZER_NAMES} "
             "and a finite rate > 0")
    _check(len(set(self.solvers)) == len(self.solvers), "control.solvers", self.solvers,
           "lists a solver twice")
    for name, values, ok, why in (
        ("sweep_learning_rates", self.sweep_learning_rates, lambda v: v > 0, "must be > 0"),
        ("sweep_grad_steps", self.sweep_grad_steps, lambda v: v >= 1, "must be >= 1"),
        ("sweep_waypoints", self.sweep_waypoints, lambda v: v >= 1,
         "must be >= 1 (the target itself is the last waypoint)"),
        ("sweep_switch_tols", self.sweep_switch_tols, lambda v: v >= 0, "must be >= 0"),
        ("sweep_horizons", self.sweep_horizons, lambda v: v >= 1, "must be >= 1")):
      _check(len(values) >= 1 and all(ok(v) for v in values), f"control.{name}", values,
             f"need at least one value; each {why}")
    _check(self.sweep_suite in ("paper", "extended"), "control.sweep_suite", self.sweep_suite,
           "choose paper or extended")
    _check(self.tasks.max_travel_steps <= self.n_steps, "control.tasks.max_travel_steps",
           self.tasks.max_travel_steps, f"must not exceed control.n_steps={self.n_steps}, "
           "or some tasks could not be done within an episode")
    self.tasks.validate()
    self.study.validate()
    self.robustness.validate()
    self.handover.validate()
    self.perturb.validate()


@dataclasses.dataclass(frozen=True)
class EquilibriaConfig:
  """The equilibrium dataset: settled states for the static P2FT/F2PT (dlom_jax.data.equilibria)."""

  # Some paths pull the rod taut and tear its weld, and some end unsettled: those are kept
  # with their flags and left out of the splits, so more are drawn than the 50,000 needed.
  n_equilibria: int = 60_000
  chunk_equilibria: int = 15_000  # per compiled call and per file on disk
  # Its own seed: the task suites draw their poses from control.tasks.seed (0) and PPO's
  # training pool from ppo.task_seed (1000).
  seed: int = 2_000
  # Pairs of items that share an end pose but start from different arcs: how often one
  # pose holds more than one equilibrium.
  shared_pose_fraction: float = 0.25
  # Gripper travel from the start arc at u_max (control steps, one program shape for every
  # chunk: start arcs are redrawn until the path fits), then holding still.
  move_steps: int = 150
  settle_steps: int = 100
  # Who finds the equilibria: "mjx", the simulator settling (a GPU's work at this size), or
  # "exact", the static map's continuation along the same paths (minutes on a CPU; where a
  # path crosses a fold, the simulator's rod would snap and the item is dropped).
  source: str = "mjx"
  split: tuple[float, float, float] = (0.8, 0.1, 0.1)  # train, val, held-out test
  split_seed: int = 0

  def validate(self) -> None:
    for name in ("n_equilibria", "chunk_equilibria", "move_steps", "settle_steps"):
      _check(getattr(self, name) >= 1, f"equilibria.{name}", getattr(self, name),
             "must be positive")
    _check(self.source in ("mjx", "exact"), "equilibria.source", self.source,
           "choose mjx (the simulator) or exact (the static map's continuation)")
    _check(0.0 <= self.shared_pose_fraction <= 1.0, "equilibria.shared_pose_fraction",
           self.shared_pose_fraction, "must lie in [0, 1]")
    _check(len(self.split) == 3 and all(f >= 0 for f in self.split)
           and abs(sum(self.split) - 1.0) < 1e-6, "equilibria.split", self.split,
           "need three non-negative fractions (train, val, test) that sum to 1")


# The static representation models (dlom_jax.train.static): the paper's two MLPs, and a wider
# F2PT as an extra row.
STATIC_MODELS = ("p2ft", "f2pt", "f2pt_wide")


@dataclasses.dataclass(frozen=True)
class StaticsConfig:
  """P2FT and F2PT trained on the equilibrium dataset (dlom_jax.train.static)."""

  models: tuple[str, ...] = STATIC_MODELS
  # p2ft and f2pt take the paper's sizes (transformers.p2ft_hidden, f2pt_hidden); the
  # extra row is wider.
  wide_hidden: tuple[int, ...] = (256, 256, 256, 256)
  train: TrainConfig = TrainConfig(steps=100_000, eval_every=5_000)

  def validate(self) -> None:
    _check_models("statics.models", self.models, STATIC_MODELS)
    _check(all(w >= 1 for w in self.wide_hidden), "statics.wide_hidden", self.wide_hidden,
           "widths must be positive")
    self.train.validate("statics.train")


@dataclasses.dataclass(frozen=True)
class PPOConfig:
  """The RL baseline: brax's PPO on the MJX environment (dlom_jax.rl)."""

  num_timesteps: int = 20_000_000
  num_envs: int = 2048
  episode_length: int = 200  # the paper's step limit
  unroll_length: int = 20
  batch_size: int = 256
  num_minibatches: int = 16
  num_updates_per_batch: int = 4
  learning_rate: float = 3e-4
  entropy_cost: float = 1e-3
  discounting: float = 0.97
  reward_scaling: float = 10.0
  # Gradient-norm clip per update (0: none, brax's own default). A first paper-scale run
  # without it logged a mean KL of 1411 per update from a few far-off samples; 1.0 is
  # what mujoco_playground's brax PPO configs use.
  max_grad_norm: float = 1.0
  # The paper: actor and critic are each an MLP with three hidden layers of 512.
  hidden: tuple[int, ...] = (512, 512, 512)
  # Evaluations, the one before training included; 1: only the one after training.
  num_evals: int = 10
  num_eval_envs: int = 256
  include_wrench: bool = True  # the observation's optional wrench
  # Keypoint 0 of the shape and of the target is the clamped end, which never moves: in
  # training its observation normaliser's scale sits at brax's floor (1e-6 m), so any
  # sensing noise on it saturates the policy (pretrained/ppo under 5 mm of keypoint noise:
  # 0% success, docs/control.md). False leaves it out of the observation. True, for now,
  # because the committed policy was trained with it; a policy trained without it has not
  # been measured.
  observe_clamped_keypoint: bool = True
  # True: the observation's keypoint 0 is the clamped end's known position (the target's
  # keypoint 0, which every shape of the rod shares), not the measured one. Without noise
  # the two are the same point, so a policy trained either way sees the same input; under
  # keypoint noise the input its normaliser divides by 1e-6 m stays clean. An evaluation
  # choice as much as a training one: the committed policy was trained with it False.
  known_clamped_keypoint: bool = False
  # Training tasks come from the task suites' generator under another seed, so the
  # evaluation tasks stay held out.
  task_seed: int = 1_000
  task_pool: int = 256
  seed: int = 0

  def validate(self) -> None:
    _check(self.num_envs >= 1, "ppo.num_envs", self.num_envs, "must be positive")
    _check((self.batch_size * self.num_minibatches) % self.num_envs == 0,
           "ppo.num_minibatches", self.num_minibatches,
           f"batch_size * num_minibatches must be a multiple of num_envs={self.num_envs}")
    _check(self.episode_length >= 1, "ppo.episode_length", self.episode_length, "must be positive")
    _check(self.max_grad_norm >= 0, "ppo.max_grad_norm", self.max_grad_norm,
           "must be >= 0 (0: no clipping)")
    for name in ("num_timesteps", "unroll_length", "batch_size", "num_minibatches",
                 "num_updates_per_batch", "num_evals", "num_eval_envs", "task_pool"):
      _check(getattr(self, name) >= 1, f"ppo.{name}", getattr(self, name), "must be positive")
    _check(self.learning_rate > 0, "ppo.learning_rate", self.learning_rate, "must be positive")
    _check(self.entropy_cost >= 0, "ppo.entropy_cost", self.entropy_cost, "must be >= 0")
    _check(0 < self.discounting <= 1, "ppo.discounting", self.discounting, "must lie in (0, 1]")
    _check(self.reward_scaling > 0, "ppo.reward_scaling", self.reward_scaling,
           "must be positive")
    _check(len(self.hidden) >= 1 and all(w >= 1 for w in self.hidden), "ppo.hidden",
           self.hidden, "need at least one hidden layer, each width positive")
    _check(self.observe_clamped_keypoint or not self.known_clamped_keypoint,
           "ppo.known_clamped_keypoint", self.known_clamped_keypoint,
           "needs ppo.observe_clamped_keypoint=true (it sets the keypoint that false leaves "
           "out)")


@dataclasses.dataclass(frozen=True)
class BenchConfig:
  """Simulator and multi-device scaling benchmark sizes."""

  batch_sizes: tuple[int, ...] = (1, 16, 256, 1024, 4096)
  n_control_steps: int = 20
  repeats: int = 3
  cpu_batch_sizes: tuple[int, ...] = (1, 16, 256)
  paper_trajectories: int = 3000
  paper_steps: int = 150
  # experiments.bench_scaling: device counts (empty: 1, 2, 4, ... and all local devices;
  # 1 is always added, as every efficiency is against it).
  scaling_device_counts: tuple[int, ...] = ()
  scaling_data_factor: int = 8  # collection: the preset's data.n_trajectories times this
  scaling_task_factor: int = 1  # sweep: the suite's tasks repeated this many times at least
  # Sweep: closed-loop segments of control.segment_steps (shorter if the episode is too
  # short for as many) run per device count, the first with the compile; 0 runs whole
  # episodes. The per-step cost does not change along an episode, so a few segments give
  # the steady state.
  scaling_sweep_segments: int = 3
  scaling_train_steps: int = 500  # training: steps of the warm-up chunk and of the timed one
  # experiments.bench_perf: the closed loop runs this many segments of
  # control.segment_steps per form, the first with the compile; and whether it times the
  # preset's dataset collected cold.
  perf_segments: int = 3
  perf_dataset: bool = True

  def validate(self) -> None:
    for name in ("scaling_data_factor", "scaling_task_factor", "scaling_train_steps"):
      _check(getattr(self, name) >= 1, f"bench.{name}", getattr(self, name), "must be positive")
    _check(self.scaling_sweep_segments >= 0, "bench.scaling_sweep_segments",
           self.scaling_sweep_segments, "must be non-negative")
    _check(self.perf_segments >= 2, "bench.perf_segments", self.perf_segments,
           "need 2 or more: the first holds the compile")


@dataclasses.dataclass(frozen=True)
class Config:
  """Top-level config: one section per stage of the pipeline."""

  name: str = "paper"
  seed: int = 0
  sim: SimConfig = SimConfig()
  data: DataConfig = DataConfig()
  transformers: TransformersConfig = TransformersConfig()
  dynamics: DynamicsConfig = DynamicsConfig()
  control: ControlConfig = ControlConfig()
  ppo: PPOConfig = PPOConfig()
  equilibria: EquilibriaConfig = EquilibriaConfig()
  statics: StaticsConfig = StaticsConfig()
  bench: BenchConfig = BenchConfig()

  def validate(self) -> "Config":
    # First, as some checks below compute with the values (control_dt / timestep).
    _walk_numbers(self, integers=False)
    _check(self.dynamics.rigid_neighbours <= self.sim.n_keypoints - 2,
           "dynamics.rigid_neighbours", self.dynamics.rigid_neighbours,
           f"the rod has sim.n_keypoints={self.sim.n_keypoints}: at most "
           f"{self.sim.n_keypoints - 2} neighbours of the grasped node can move with it")
    self.sim.validate()
    self.data.validate(self.sim)
    self.transformers.validate()
    self.dynamics.validate()
    self.control.validate()
    self.control.perturb.validate(self.sim.n_keypoints)
    self.ppo.validate()
    self.equilibria.validate()
    self.statics.validate()
    _check(self.equilibria.seed not in (self.control.tasks.seed, self.ppo.task_seed),
           "equilibria.seed", self.equilibria.seed,
           "must differ from control.tasks.seed and ppo.task_seed: the equilibria are held "
           "apart from the task suites and PPO's training pool")
    self.bench.validate()
    # The sections above name what each count means; this catches the ones they leave out.
    _walk_numbers(self, integers=True)
    return self


class ConfigError(ValueError):
  """An impossible or unknown configuration value."""


def _walk_numbers(section: Any, integers: bool, where: str = "") -> None:
  """Every real value of the config must be finite (``integers=False``) and every whole
  number, a count, size, number of steps or seed, >= 0 (``integers=True``): no field means
  anything at inf, nan or below zero."""
  for field in dataclasses.fields(section):
    value = getattr(section, field.name)
    name = f"{where}{field.name}"
    if dataclasses.is_dataclass(value):
      _walk_numbers(value, integers, f"{name}.")
      continue
    for v in value if isinstance(value, tuple) else (value,):
      if isinstance(v, bool) or not isinstance(v, numbers.Real):
        continue
      if isinstance(v, numbers.Integral):
        _check(not integers or v >= 0, name, value, "must be >= 0")
      else:
        _check(integers or math.isfinite(v), name, value, "must be finite")


def _check_models(field: str, models: tuple[str, ...], known: tuple[str, ...]) -> None:
  _check(len(models) > 0 and len(set(models)) == len(models), field, models,
         "name at least one model, each once")
  for m in models:
    _check(m in known, field, models, f"{m!r} is not one of {known}")


def _check(ok: bool, field: str, value: Any, why: str) -> None:
  if not ok:
    raise ConfigError(f"{field}={value!r}: {why}")
