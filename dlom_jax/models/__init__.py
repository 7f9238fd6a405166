"""Learned models: the representation transformers (P2FT, F2PT and the paper's ViT and DiT
alternatives, :mod:`~dlom_jax.models.representation`) and the dynamics models (EA-PE-GAT
and its four baselines, :mod:`~dlom_jax.models.dynamics`), with their shared layers."""

from dlom_jax.models.layers import MLP, TransformerBlock
from dlom_jax.models.representation import (NAMES, RepresentationModel, build, from_card,
                                            load_model)

__all__ = ["MLP", "NAMES", "RepresentationModel", "TransformerBlock", "build", "from_card",
           "load_model"]
