"""The representation transformers: P2FT (keypoints -> wrench) and F2PT (wrench -> keypoints).

The paper's pair are MLPs (``p2ft``, ``f2pt``). Its two heavier alternatives are here
too, for its comparison: ``vit_p2ft`` (keypoints as tokens, a [CLS] token regresses
the wrench) and ``dit_f2pt`` (a denoising diffusion transformer over the keypoints,
conditioned on the wrench).

As in learning_to_simulate, each learnable core (a Flax module) sees only normalised
values; :class:`RepresentationModel` owns the normalisation with the training split's
statistics, the loss, and (for the DiT) the diffusion sampler. Everything is a pure
function of ``params``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax.config import REPRESENTATION_MODELS, TransformersConfig
from dlom_jax.data.dataset import FieldStats
from dlom_jax.models.layers import MLP, TransformerBlock, timestep_embedding
from dlom_jax.utils import concrete

NAMES = REPRESENTATION_MODELS


class _KeypointTransformer(nn.Module):
  """Shared fields of the token models: keypoints are tokens of width ``dim``."""

  n_keypoints: int
  dim: int
  depth: int
  heads: int
  mlp_dim: int

  def tokens(self, x: jax.Array, extra: int = 0) -> jax.Array:
    """Embeds flat keypoints (..., K*2) as (..., extra + K, dim) with learned positions;
    ``extra`` (0 or 1) puts a learned [CLS] token first."""
    if extra not in (0, 1):
      raise ValueError(f"extra={extra!r}: 0 or 1 [CLS] token")
    tokens = nn.Dense(self.dim)(x.reshape(x.shape[:-1] + (self.n_keypoints, 2)))
    if extra:
      cls = self.param("cls", nn.initializers.normal(0.02), (self.dim,))
      tokens = jnp.concatenate([jnp.broadcast_to(cls, tokens.shape[:-2] + (1, self.dim)),
                                tokens], axis=-2)
    return tokens + self.param("pos", nn.initializers.normal(0.02),
                               (self.n_keypoints + extra, self.dim))


class ViTP2FT(_KeypointTransformer):
  """Keypoints (..., K*2) -> wrench (..., 3): a ViT over keypoint tokens with [CLS]."""

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    tokens = self.tokens(x, extra=1)
    for _ in range(self.depth):
      tokens = TransformerBlock(self.dim, self.heads, self.mlp_dim)(tokens)
    return nn.Dense(3)(nn.LayerNorm()(tokens[..., 0, :]))


class DiTDenoiser(_KeypointTransformer):
  """Predicts the noise in noisy keypoints (..., K*2) at step t, given the wrench (..., 3)."""

  @nn.compact
  def __call__(self, x_t: jax.Array, t: jax.Array, wrench: jax.Array) -> jax.Array:
    tokens = self.tokens(x_t)
    cond = (MLP((self.dim,), self.dim, "silu")(timestep_embedding(t, self.dim))
            + MLP((self.dim,), self.dim, "silu")(wrench))
    for _ in range(self.depth):
      tokens = TransformerBlock(self.dim, self.heads, self.mlp_dim)(tokens, cond)
    mod = nn.Dense(2 * self.dim, kernel_init=nn.initializers.zeros)(nn.silu(cond))
    shift, scale = [m[..., None, :] for m in jnp.split(mod, 2, axis=-1)]
    tokens = nn.LayerNorm(use_scale=False, use_bias=False)(tokens) * (1 + scale) + shift
    eps = nn.Dense(2, kernel_init=nn.initializers.zeros)(tokens)
    return eps.reshape(x_t.shape)


@dataclasses.dataclass(frozen=True)
class Diffusion:
  """DDPM with a linear beta schedule; sampling is ancestral, in ``lax.scan``."""

  steps: int
  beta_start: float = 1e-4
  beta_end: float = 0.02

  def schedule(self):
    betas = jnp.linspace(self.beta_start, self.beta_end, self.steps)
    alphas = 1.0 - betas
    return betas, alphas, jnp.cumprod(alphas)


@dataclasses.dataclass(frozen=True)
class RepresentationModel:
  """One transformer with its normalisation: ``predict(params, x)`` in physical units.

  x and y are flat: keypoints (..., K*2) in m and wrench (..., 3) as [Fx, Fy, Mz].
  """

  name: str
  net: nn.Module
  x_stats: FieldStats
  y_stats: FieldStats
  diffusion: Optional[Diffusion] = None
  # The per-feature (min, max) of the training inputs, if recorded: a concrete input
  # outside it (by more than a tenth of the range) is refused rather than extrapolated.
  x_range: Optional[tuple] = None
  # What the model was trained on: "moving" (the trajectory dataset) or "equilibria".
  trained_on: str = "moving"

  @property
  def in_dim(self) -> int:
    return int(self.x_stats.mean.size)

  def init(self, key: jax.Array) -> Any:
    """Fresh parameters."""
    # One program, not one per op as flax's eager init (see DynamicsModel.init).
    return jax.jit(self._init)(key)

  def _init(self, key: jax.Array) -> Any:
    x = jnp.zeros((1, self.in_dim))
    if self.diffusion is None:
      return self.net.init(key, x)
    y = jnp.zeros((1, self.y_stats.mean.size))
    return self.net.init(key, y, jnp.zeros((1,), jnp.int32), x)

  def outside_range(self, x: Any) -> np.ndarray:
    """(N,) for a concrete ``x`` (..., in) flattened to N rows: whether each lies outside
    the trained range, with a margin of a tenth of the range on either side."""
    values = np.asarray(x, np.float64).reshape(-1, self.in_dim)
    if self.x_range is None:
      return np.zeros(len(values), bool)
    return np.any(self._outside(values), axis=-1)

  def _outside(self, values: np.ndarray) -> np.ndarray:
    lo, hi = (np.asarray(v, np.float64) for v in self.x_range)
    margin = 0.1 * (hi - lo)
    return (values < lo - margin) | (values > hi + margin)

  def check_input(self, x: Any) -> None:
    """Raises ValueError if ``x`` is not (..., in), or if a concrete ``x`` is not finite or
    lies outside the trained range.

    Traced inputs (inside ``jit``) cannot be read and pass the value checks; the planner's
    host-side entry points call this on the wrenches they plan from.
    """
    shape = np.shape(x)
    if len(shape) < 1 or shape[-1] != self.in_dim:
      raise ValueError(f"{self.name}: input of shape {shape}, expected (..., {self.in_dim})")
    values = concrete(x, np.float64)
    if values is None:
      return
    values = values.reshape(-1, self.in_dim)
    if not np.isfinite(values).all():
      row = int(np.nonzero(~np.isfinite(values).all(-1))[0][0])
      raise ValueError(f"{self.name}: input row {row} = {values[row].round(6).tolist()} is "
                       "not finite")
    if self.x_range is None:
      return
    bad = np.nonzero(self._outside(values))
    if bad[0].size:
      lo, hi = (np.asarray(v, np.float64) for v in self.x_range)
      row, col = int(bad[0][0]), int(bad[1][0])
      what = "wrench" if self.in_dim == 3 else "keypoint coordinate"
      raise ValueError(f"{self.name}: input {values[row].round(6).tolist()} has {what} "
                       f"component {col} = {values[row, col]:.6g}, outside the trained range "
                       f"[{lo[col]:.6g}, {hi[col]:.6g}] (with a 10% margin); the model "
                       f"would extrapolate")

  def predict(self, params: Any, x: jax.Array, key: Optional[jax.Array] = None) -> jax.Array:
    """(..., in) -> (..., out). The DiT draws one sample (``key`` defaults to a fixed one).
    A concrete input outside the trained range is refused (:meth:`check_input`)."""
    self.check_input(x)
    xn = self.x_stats.normalize(x)
    if self.diffusion is None:
      return self.y_stats.denormalize(self.net.apply(params, xn))
    key = jax.random.PRNGKey(0) if key is None else key
    betas, alphas, alpha_bar = self.diffusion.schedule()
    shape = x.shape[:-1] + (self.y_stats.mean.size,)
    k0, key = jax.random.split(key)

    def step(y, inputs):
      t, k = inputs
      eps = self.net.apply(params, y, jnp.full(shape[:-1], t), xn)
      mean = (y - betas[t] / jnp.sqrt(1.0 - alpha_bar[t]) * eps) / jnp.sqrt(alphas[t])
      noise = jnp.where(t > 0, jnp.sqrt(betas[t]), 0.0) * jax.random.normal(k, shape)
      return mean + noise, None

    ts = jnp.arange(self.diffusion.steps - 1, -1, -1)
    y, _ = jax.lax.scan(step, jax.random.normal(k0, shape),
                        (ts, jax.random.split(key, self.diffusion.steps)))
    return self.y_stats.denormalize(y)

  def loss(self, params: Any, batch: dict, key: jax.Array) -> jax.Array:
    """L2 loss in normalised output units (the DiT: on the predicted noise)."""
    xn = self.x_stats.normalize(batch["x"])
    yn = self.y_stats.normalize(batch["y"])
    if self.diffusion is None:
      return jnp.mean(jnp.square(self.net.apply(params, xn) - yn))
    k_t, k_eps = jax.random.split(key)
    _, _, alpha_bar = self.diffusion.schedule()
    t = jax.random.randint(k_t, yn.shape[:-1], 0, self.diffusion.steps)
    eps = jax.random.normal(k_eps, yn.shape)
    a = alpha_bar[t][..., None]
    y_t = jnp.sqrt(a) * yn + jnp.sqrt(1.0 - a) * eps
    return jnp.mean(jnp.square(self.net.apply(params, y_t, t, xn) - eps))

  def card(self) -> dict:
    """What :func:`from_card` needs to rebuild this model (stored beside its checkpoint)."""
    card = {"kind": "representation", "name": self.name,
            "net": {f.name: getattr(self.net, f.name) for f in dataclasses.fields(self.net)
                    if f.name not in ("parent", "name")},
            "x_stats": self.x_stats.to_dict(), "y_stats": self.y_stats.to_dict(),
            "diffusion": dataclasses.asdict(self.diffusion) if self.diffusion else None}
    if self.x_range is not None:  # left out otherwise: older cards stay equal
      card["x_range"] = [list(v) for v in self.x_range]
    if self.trained_on != "moving":
      card["trained_on"] = self.trained_on
    return card


def build(name: str, cfg: TransformersConfig, keypoint_stats: FieldStats,
          wrench_stats: FieldStats) -> RepresentationModel:
  """The named transformer with the training split's keypoint and wrench statistics."""
  kp = FieldStats(keypoint_stats.mean.reshape(-1), keypoint_stats.std.reshape(-1))
  n_kp = kp.mean.size // 2
  if name == "p2ft":
    return RepresentationModel(name, MLP(cfg.p2ft_hidden, 3), kp, wrench_stats)
  if name == "f2pt":
    return RepresentationModel(name, MLP(cfg.f2pt_hidden, 2 * n_kp), wrench_stats, kp)
  if name == "vit_p2ft":
    net = ViTP2FT(n_kp, cfg.vit_dim, cfg.vit_depth, cfg.vit_heads, cfg.vit_mlp_dim)
    return RepresentationModel(name, net, kp, wrench_stats)
  if name == "dit_f2pt":
    net = DiTDenoiser(n_kp, cfg.dit_dim, cfg.dit_depth, cfg.dit_heads, cfg.dit_mlp_dim)
    return RepresentationModel(name, net, wrench_stats, kp, Diffusion(cfg.dit_steps))
  raise ValueError(f"transformer {name!r}: unknown, choose one of {NAMES}")


_NETS = {"p2ft": MLP, "f2pt": MLP, "vit_p2ft": ViTP2FT, "dit_f2pt": DiTDenoiser}


def from_card(card: dict) -> RepresentationModel:
  """Rebuilds a model from :meth:`RepresentationModel.card`."""
  net_kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in card["net"].items()}
  diffusion = Diffusion(**card["diffusion"]) if card.get("diffusion") else None
  x_range = card.get("x_range")
  return RepresentationModel(card["name"], _NETS[card["name"]](**net_kwargs),
                             FieldStats.from_dict(card["x_stats"]),
                             FieldStats.from_dict(card["y_stats"]), diffusion,
                             x_range=None if x_range is None else tuple(map(tuple, x_range)),
                             trained_on=card.get("trained_on", "moving"))


def load_model(workdir) -> tuple[RepresentationModel, Any]:
  """(model, best params) rebuilt from a model directory alone (see dlom_jax.train)."""
  from dlom_jax.train.trainer import load_model as load

  return load(workdir, from_card, "representation")
