"""EA-PE-GAT and its baselines: learned one-step dynamics of the keypoints.

Every graph variant is one :class:`GraphDynamics` core with two switches, so the
baselines are configurations of the same code:

=============  =======================  ===================================
model          explicit action encoder  property extractor over H states
=============  =======================  ===================================
``ea_pe_gat``  yes                      2 stacked GRUs (128)
``ea_gat``     yes                      MLP, 3 x 128 hidden
``pe_gat``     no (action in the GRU)   2 stacked GRUs (128)
``ga_net``     no (action in features)  MLP graph encoder, 3 x 128 hidden
=============  =======================  ===================================

``mlp`` is the paper's MLP baseline (64-128-128-128-64) on the flattened history.

As in learning_to_simulate, the learnable cores see only normalised features and
predict a normalised displacement; :class:`DynamicsModel` owns graph construction,
feature building, normalisation, noise injection and integration, and exposes pure
``predict(params, ...)``, ``loss(params, batch, key)`` and a differentiable
``rollout(params, ...)`` in ``lax.scan`` for the MPC.

Inputs of one step (K keypoints, H history states, the current state last):
keypoints (H, K, 2), actions (H, 3) where actions[-1] is the action about to be
applied and actions[j] moved state j to j + 1, and the end-effector pose (3,) now.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax.config import DynamicsConfig
from dlom_jax.models.layers import GRU, MLP, TransformerBlock
from dlom_jax.sim.env import Workspace, project_command

NAMES = ("ea_pe_gat", "ea_gat", "pe_gat", "ga_net", "mlp")
# How a rollout differentiates through the plant's workspace projection (DynamicsModel).
PROJECTION_GRADIENTS = ("exact", "straight_through")
VARIANTS = {  # name -> (explicit action encoder, property extractor)
    "ea_pe_gat": (True, "gru"),
    "ea_gat": (True, "mlp"),
    "pe_gat": (False, "gru"),
    "ga_net": (False, "mlp"),
}
FIXED, GRASPED, INTERNAL = 0, 1, 2


def explicit_action_encoder(keypoints: jax.Array, ee_pose: jax.Array, action: jax.Array,
                            dt: float, rigid: jax.Array) -> jax.Array:
  """The paper's rigid-motion update of the grasped node and its neighbours.

  x_i' = r_e + dr_e + R(dθ) (x_i - r_e) for the nodes where ``rigid`` (K,) is true;
  the others keep their positions. keypoints (K, 2), ee_pose (3,) = [r_e, θ_e],
  action (3,) = [dx, dy, dθ] as velocities over ``dt``.
  """
  r_e = ee_pose[:2]
  d_r = action[:2] * dt
  d_theta = action[2] * dt
  c, s = jnp.cos(d_theta), jnp.sin(d_theta)
  rot = jnp.array([[c, -s], [s, c]])
  moved = r_e + d_r + (keypoints - r_e) @ rot.T
  return jnp.where(rigid[:, None], moved, keypoints)


def radius_graph(positions: jax.Array, radius: float) -> jax.Array:
  """(K, K) bool mask of directed edges j -> i between distinct nodes closer than radius.

  The edge count is static (all K (K - 1) ordered pairs) and the mask selects the
  real ones, so the graph can be rebuilt under ``jit`` at every step.
  """
  d = jnp.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=-1)
  return (d < radius) & ~jnp.eye(positions.shape[0], dtype=bool)


def node_types(n_keypoints: int) -> np.ndarray:
  """(K, 3) one-hot [fixed, grasped, internal]: keypoint 0 is clamped, the last grasped."""
  kind = np.full(n_keypoints, INTERNAL)
  kind[0], kind[-1] = FIXED, GRASPED
  return np.eye(3, dtype=np.float32)[kind]


class GraphDynamics(nn.Module):
  """Property extractor, then f_L on edges, masked sum per receiver, f_G, f_D per node.

  history (K, H, F_h) per-node history features, nodes (K, F_n) current features,
  positions (K, 2) for the edge geometry, mask (K, K) receiver i <- sender j.
  Returns the normalised displacement (K, 2). Batch axes are added by vmap.
  """

  extractor: str  # "gru" | "mlp"
  latent: int
  gru_layers: int
  mlp_layers: int
  depth: int
  heads: int
  head_dim: int
  mlp_dim: int

  @nn.compact
  def __call__(self, history, nodes, positions, mask):
    hidden = (self.latent,) * self.mlp_layers
    if self.extractor == "gru":
      h = history
      for i in range(self.gru_layers):
        # nn.RNN(nn.GRUCell)'s parameters, as fewer and larger products, with no loop
        # nested in the rollout's scan (see GRU): a step of this small network on a GPU
        # costs what its kernel launches cost.
        h = GRU(self.latent, name=f"GRUCell_{i}")(h)
      props = h[:, -1]
    else:
      props = MLP(hidden, self.latent)(history.reshape(history.shape[0], -1))
    # The latent graph: each node's current state with its extracted properties.
    o = MLP((self.latent,), self.latent)(jnp.concatenate([nodes, props], axis=-1))
    rel = positions[None, :, :] - positions[:, None, :]  # sender j minus receiver i
    # A plain norm has a NaN gradient at the zero self-edges, masked or not.
    dist = jnp.sqrt(jnp.sum(jnp.square(rel), axis=-1, keepdims=True) + 1e-12)
    k = o.shape[0]
    edges = jnp.concatenate([jnp.broadcast_to(o[:, None], (k, k, self.latent)),
                             jnp.broadcast_to(o[None, :], (k, k, self.latent)), rel, dist],
                            axis=-1)
    e = MLP(hidden, self.latent)(edges)  # f_L
    agg = jnp.sum(jnp.where(mask[..., None], e, 0.0), axis=1)
    g = agg
    for _ in range(self.depth):  # f_G: a Transformer encoder over the nodes
      g = TransformerBlock(self.latent, self.heads, self.mlp_dim, head_dim=self.head_dim)(g)
    return MLP(hidden, 2)(jnp.concatenate([o, g], axis=-1))  # f_D


@dataclasses.dataclass(frozen=True)
class DynamicsStats:
  """Scales from the training split: one-step keypoint displacement (m) and actions."""

  step_std: float
  action_std: tuple[float, float, float]

  @classmethod
  def from_dataset(cls, ds, indices) -> "DynamicsStats":
    kp = ds["keypoints"][indices]
    step = np.diff(kp, axis=1)[:, :, 1:]  # the clamped keypoint never moves
    if not (np.isfinite(step.std()) and step.std() > 0):
      raise ValueError(f"the training split's one-step keypoint displacement has std "
                       f"{float(step.std())!r}: the rod never moves (or holds NaN); the "
                       "model's output scale would divide by it")
    # A component the data never varies (a policy that never turns) is left unscaled, as
    # Dataset.stats does, instead of being multiplied by ~1e9.
    action_std = ds["actions"][indices].reshape(-1, 3).std(0)
    return cls(float(step.std()), tuple(float(v) if v >= 1e-9 else 1.0 for v in action_std))


@dataclasses.dataclass(frozen=True)
class DynamicsModel:
  """One dynamics model with its features and normalisation (see module docstring)."""

  name: str
  net: nn.Module
  cfg: DynamicsConfig
  stats: DynamicsStats
  n_keypoints: int
  dt: float
  # lax.scan unroll of ``rollout``: fewer loop iterations per solve, at more compile time.
  # How the rollout runs, not what it computes, so it is not part of the card.
  unroll: int = 1
  # The plant's command limits (dlom_jax.sim.env.Workspace), applied to every action of
  # ``advance`` and ``rollout`` as the simulator applies them: the MPC then plans with the
  # velocities the robot will actually execute, also at the workspace's rim. None for
  # recorded actions, which the simulator already applied. A property of the plant, not of
  # the learned model, so it is not part of the card either (see :meth:`for_plant`).
  workspace: Workspace | None = None
  # The derivative the rollout takes through the workspace projection (PROJECTION_GRADIENTS):
  # "exact" that of the projection itself, zero for whatever it clips (theta at ±max_angle,
  # the rim's outward direction); "straight_through" that of the unprojected pose + u·dt,
  # with the forward pass still the projected one. Exact stalls some MPC solves whose
  # intermediate plans touch a bound (docs/control.md).
  projection_gradient: str = "exact"

  @property
  def history(self) -> int:
    return self.cfg.history

  @property
  def uses_action_encoder(self) -> bool:
    return VARIANTS.get(self.name, (False, None))[0]

  def _rigid(self) -> np.ndarray:
    rigid = np.zeros(self.n_keypoints, bool)
    rigid[self.n_keypoints - 1 - self.cfg.rigid_neighbours:] = True
    return rigid

  def _inputs(self, keypoints, actions, ee_pose):
    """Features of one sample; returns (net inputs, base positions x̃ the output adds to)."""
    step = self.stats.step_std
    act = actions / jnp.asarray(self.stats.action_std)
    velocity = jnp.concatenate([jnp.zeros_like(keypoints[:1]), jnp.diff(keypoints, axis=0)]) / step
    if self.name == "mlp":
      x = jnp.concatenate([keypoints.reshape(-1), velocity.reshape(-1), act.reshape(-1)])
      return (x,), keypoints[-1]
    types = jnp.asarray(node_types(self.n_keypoints))
    h, k = keypoints.shape[:2]
    history = [jnp.swapaxes(keypoints, 0, 1), jnp.swapaxes(velocity, 0, 1),
               jnp.broadcast_to(types[:, None], (k, h, 3))]
    current = keypoints[-1]
    if self.uses_action_encoder:
      base = explicit_action_encoder(current, ee_pose, actions[-1], self.dt,
                                     jnp.asarray(self._rigid()))
      nodes = jnp.concatenate([base, (base - current) / step, types], axis=-1)
    else:
      # The action enters as features of every node and history step.
      history.append(jnp.broadcast_to(act[None], (k, h, 3)))
      base = current
      nodes = jnp.concatenate([current, jnp.broadcast_to(act[-1], (k, 3)), types], axis=-1)
    mask = radius_graph(base, self.cfg.radius)
    return (jnp.concatenate(history, axis=-1), nodes, base, mask), base

  def _apply_one(self, params, keypoints, actions, ee_pose):
    inputs, base = self._inputs(keypoints, actions, ee_pose)
    delta = self.net.apply(params, *inputs).reshape(self.n_keypoints, 2)
    # The clamped keypoint does not move.
    delta = delta.at[0].set(0.0)
    return base + self.stats.step_std * delta

  def _check_shapes(self, **given) -> None:
    """Each ``name=(array, expected shape)``: a history of another length or a rod of
    another keypoint count would run, through vmap and the graph, and predict nonsense."""
    for name, (x, shape) in given.items():
      if np.shape(x) != tuple(shape):
        raise ValueError(f"{self.name}: {name} of shape {np.shape(x)}, expected {tuple(shape)} "
                         f"(history H={self.history}, K={self.n_keypoints} keypoints)")

  def init(self, key: jax.Array) -> Any:
    """Fresh parameters."""
    # One program: flax's eager init compiles each of its ops apart (8 s against 2.5 s for
    # the quick preset's EA-PE-GAT on a CPU).
    return jax.jit(self._init)(key)

  def _init(self, key: jax.Array) -> Any:
    kp = jnp.zeros((self.history, self.n_keypoints, 2))
    inputs, _ = self._inputs(kp, jnp.zeros((self.history, 3)), jnp.zeros(3))
    return self.net.init(key, *inputs)

  def predict(self, params: Any, keypoints: jax.Array, actions: jax.Array,
              ee_pose: jax.Array) -> jax.Array:
    """Next keypoints (..., K, 2) from keypoints (..., H, K, 2), actions (..., H, 3) and
    ee_pose (..., 3)."""
    lead = np.shape(keypoints)[:-3]
    self._check_shapes(keypoints=(keypoints, lead + (self.history, self.n_keypoints, 2)),
                       actions=(actions, lead + (self.history, 3)),
                       ee_pose=(ee_pose, lead + (3,)))
    fn = lambda k, a, p: self._apply_one(params, k, a, p)
    for _ in range(keypoints.ndim - 3):
      fn = jax.vmap(fn)
    return fn(keypoints, actions, ee_pose)

  def loss(self, params: Any, batch: dict, key: jax.Array, noise: bool = True) -> jax.Array:
    """One-step L2 loss on the normalised displacement, with noise on the inputs.

    batch: keypoints (B, H+1, K, 2), actions (B, H, 3), ee_pose (B, H+1, 3).
    ``noise=False`` gives the clean one-step error (for validation).
    """
    kp = batch["keypoints"][:, :self.history]
    target = batch["keypoints"][:, self.history]
    if noise and self.cfg.noise > 0:
      noise = self.cfg.noise * self.stats.step_std * jax.random.normal(key, kp.shape)
      kp = kp + noise.at[..., 0, :].set(0.0)  # the clamped keypoint is known exactly
    pred = self.predict(params, kp, batch["actions"], batch["ee_pose"][:, self.history - 1])
    return jnp.mean(jnp.square((pred - target)[:, 1:] / self.stats.step_std))

  def for_plant(self, workspace: Workspace, projection_gradient: str | None = None
                ) -> "DynamicsModel":
    """This model with the plant's command limits applied in its rollouts, differentiated
    through them as ``projection_gradient`` says (``control.projection_gradient``; None
    keeps the model's own, "exact" unless set)."""
    if abs(workspace.control_dt - self.dt) > 1e-9:
      raise ValueError(f"the plant's control step {workspace.control_dt} s is not the model's "
                       f"{self.dt} s: the model was trained on another sim.control_dt")
    if projection_gradient is None:
      projection_gradient = self.projection_gradient
    if projection_gradient not in PROJECTION_GRADIENTS:
      raise ValueError(f"projection_gradient={projection_gradient!r} is not one of "
                       f"{PROJECTION_GRADIENTS}")
    return dataclasses.replace(self, workspace=workspace,
                               projection_gradient=projection_gradient)

  def advance(self, params: Any, state: tuple, u: jax.Array) -> tuple[tuple, jax.Array]:
    """One predicted control step: ``state`` (history (H, K, 2), past actions (H - 1, 3),
    ee pose (3,)) under action ``u`` (3,) -> (the next state, its keypoints (K, 2)).

    With a ``workspace`` the command is first clipped and projected as the simulator
    does (:func:`dlom_jax.sim.env.project_command`), and the applied velocity is what the
    model sees, as in the data. ``projection_gradient`` picks the derivative through that
    projection; the prediction is the same either way (up to rounding).
    """
    kp, past, pose = state
    if self.workspace is None:
      next_pose = pose + u * self.dt
    else:
      next_pose, applied, _ = project_command(self.workspace, pose, u)
      if self.projection_gradient == "straight_through":
        free = pose + u * self.dt
        next_pose = free + jax.lax.stop_gradient(next_pose - free)
        applied = u + jax.lax.stop_gradient(applied - u)
      u = applied
    acts = jnp.concatenate([past, u[None]])
    nxt = self._apply_one(params, kp, acts, pose)
    return (jnp.concatenate([kp[1:], nxt[None]]), acts[1:], next_pose), nxt

  def rollout(self, params: Any, keypoints: jax.Array, past_actions: jax.Array,
              ee_pose: jax.Array, actions: jax.Array, remat: bool = True) -> jax.Array:
    """Open-loop prediction (T, K, 2) under ``actions`` (T, 3), in ``lax.scan``.

    keypoints (H, K, 2) the history, past_actions (H - 1, 3) the actions between them,
    ee_pose (3,) now. The end-effector pose advances by the applied u * dt (see
    :meth:`advance`). Differentiable in
    ``actions`` (the MPC's decision variable). With ``remat`` each step is
    rematerialised in the backward pass: the graph network's edge activations would
    otherwise take about 1.5 MB per step and task, 70 GB for 1000 tasks over a 50-step
    horizon. A single task can afford them and save the recomputed forward pass.
    """
    self._check_shapes(keypoints=(keypoints, (self.history, self.n_keypoints, 2)),
                       past_actions=(past_actions, (self.history - 1, 3)),
                       ee_pose=(ee_pose, (3,)), actions=(actions, np.shape(actions)[:1] + (3,)))
    step = functools.partial(self.advance, params)
    step = jax.checkpoint(step) if remat else step
    _, traj = jax.lax.scan(step, (keypoints, past_actions, ee_pose), actions,
                           unroll=self.unroll)
    return traj

  def card(self) -> dict:
    # Which models a run trains, how far it evaluates and how long it benches say nothing
    # of this model: a directory is reused when only they change.
    return {"kind": "dynamics", "name": self.name, "cfg": dataclasses.asdict(self.cfg),
            "stats": dataclasses.asdict(self.stats), "n_keypoints": self.n_keypoints,
            "dt": self.dt,
            "not_compared": ["cfg.models", "cfg.eval_horizon", "cfg.bench_calls",
                             "cfg.train.data_parallel"]}


def build(name: str, cfg: DynamicsConfig, stats: DynamicsStats, n_keypoints: int,
          dt: float) -> DynamicsModel:
  """The named dynamics model (one of NAMES) with the training split's scales."""
  if not 0 <= cfg.rigid_neighbours <= n_keypoints - 2:
    raise ValueError(f"dynamics.rigid_neighbours={cfg.rigid_neighbours}: need 0..{n_keypoints - 2} "
                     f"for {n_keypoints} keypoints (the clamped node never moves with the gripper)")
  if name == "mlp":
    net = MLP(cfg.mlp_hidden, 2 * n_keypoints)
  elif name in VARIANTS:
    net = GraphDynamics(VARIANTS[name][1], cfg.latent, cfg.gru_layers, cfg.mlp_layers,
                        cfg.transformer_depth, cfg.transformer_heads, cfg.transformer_head_dim,
                        cfg.transformer_mlp_dim)
  else:
    raise ValueError(f"dynamics model {name!r}: unknown, choose one of {NAMES}")
  return DynamicsModel(name, net, cfg, stats, n_keypoints, dt)


def from_card(card: dict) -> DynamicsModel:
  from dlom_jax import config as config_lib

  cfg = config_lib.from_dict(DynamicsConfig, card["cfg"])
  stats = DynamicsStats(card["stats"]["step_std"], tuple(card["stats"]["action_std"]))
  for name, kind in (("dt", (int, float)), ("n_keypoints", int)):
    value = card.get(name)
    if not isinstance(value, kind) or isinstance(value, bool) or not value > 0:
      raise ValueError(f"{name}={value!r}: the card's {name} must be a positive number")
  scales = np.asarray([stats.step_std, *stats.action_std], np.float64)
  if scales.shape != (4,) or not (np.isfinite(scales).all() and (scales > 0).all()):
    raise ValueError(f"stats {card['stats']}: step_std and the 3 action_std must be finite "
                     "and > 0 (the model's input and output scales)")
  return build(card["name"], cfg, stats, card["n_keypoints"], card["dt"])


def load_model(workdir) -> tuple[DynamicsModel, Any]:
  """(model, best params) rebuilt from a model directory alone (see dlom_jax.train)."""
  from dlom_jax.train.trainer import load_model as load

  return load(workdir, from_card, "dynamics")
