"""StarVLA's QwenOFT action head: an MLP-ResNet applied to each in-prompt action token on its own.

StarVLA's QwenOFT (the network of Embodied-R1.5-VLA-LIBERO) reads the VLM's final hidden states at
H placeholder tokens inside the prompt (the ``qwen3_vl`` backbone's ``action_tokens`` mode puts them
in ``Features.extras["action_queries"]``) and maps each one, independently, to one normalized
action: LayerNorm(D) -> Linear(D, 2D) -> ReLU -> 2 x [x + ReLU(Linear(LayerNorm(x)))] ->
LayerNorm(2D) -> Linear(2D, action_dim); L1 loss, deterministic inference, no state input.

It differs from our ``oft`` head (learned queries cross-attending through a transformer decoder to
the prefix, plus a state token): the two are separate registrations so a user can tell them apart
and StarVLA checkpoints map onto this one tensor for tensor.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch
from torch import Tensor, nn

from plug_vla.core.contracts import ActionChunk, ActionTarget, ContractError, Features, HeadLoss, Observation
from plug_vla.heads.base import Head, HeadSpec, l1_regression_loss
from plug_vla.heads.blocks import apply_preset

QUERIES = "action_queries"  # the Features.extras entry this head reads

# The width follows the backbone (feature_dim x width_mult), so presets differ in horizon only:
# StarVLA's QwenOFT LIBERO runs (examples/LIBERO yaml, action_horizon 8) and its 16-step default.
PRESETS: dict[str, dict[str, int]] = {
    "tiny": {"horizon": 8},
    "libero": {"horizon": 8, "width_mult": 2, "blocks": 2},
    "chunk16": {"horizon": 16, "width_mult": 2, "blocks": 2},
}


@dataclass
class StarVLAOFTHeadConfig:
    """``horizon``: the backbone's ``action_tokens``; ``width_mult`` x feature_dim is the MLP width
    (StarVLA: 2, from the VLM's hidden size); ``blocks``: residual blocks (StarVLA: 2)."""

    preset: str | None = None
    horizon: int = 8
    width_mult: int = 2
    blocks: int = 2

    def __post_init__(self) -> None:
        apply_preset(self, PRESETS)
        if self.horizon < 1 or self.width_mult < 1 or self.blocks < 0:
            raise ValueError(
                f"starvla_oft: horizon >= 1, width_mult >= 1, blocks >= 0; got {self.horizon}, "
                f"{self.width_mult}, {self.blocks}"
            )


class ResidualBlock(nn.Module):
    """x + ReLU(Linear(LayerNorm(x))): pre-norm feed-forward with a skip connection."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.fc = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        return x + torch.relu(self.fc(self.norm(x)))


class StarVLAOFTHead(Head):
    """StarVLA QwenOFT's per-token MLP-ResNet over in-prompt action tokens (L1 regression)."""

    Config: ClassVar[type] = StarVLAOFTHeadConfig
    wants_layer_kv: ClassVar[bool] = False
    needs_fit: ClassVar[bool] = False

    def __init__(self, config: StarVLAOFTHeadConfig, spec: HeadSpec, assets: Path | None = None) -> None:
        super().__init__(config, spec, assets)
        d, w = spec.feature_dim, spec.feature_dim * config.width_mult
        self.norm_in = nn.LayerNorm(d)
        self.fc_in = nn.Linear(d, w)
        self.blocks = nn.ModuleList(ResidualBlock(w) for _ in range(config.blocks))
        self.norm_out = nn.LayerNorm(w)
        self.fc_out = nn.Linear(w, spec.action_dim)

    def queries(self, features: Features) -> Tensor:
        q = features.extras.get(QUERIES)
        if q is None:
            raise ContractError(
                "head starvla_oft reads the in-prompt action tokens: set backbone.action_tokens "
                f"(= head.horizon, {self.horizon}) on a qwen3_vl backbone"
            )
        if q.ndim != 3 or q.shape[1] != self.horizon or q.shape[2] != self.spec.feature_dim:
            raise ContractError(
                f"head starvla_oft: action queries {tuple(q.shape)}, expected "
                f"(B, {self.horizon}, {self.spec.feature_dim}) (backbone.action_tokens must equal head.horizon)"
            )
        return q

    def predict(self, features: Features) -> Tensor:
        """(B, H, D) normalized actions, one per action token (tokens never mix)."""
        x = self.queries(features).to(self.fc_in.weight.dtype)
        x = torch.relu(self.fc_in(self.norm_in(x)))
        for block in self.blocks:
            x = block(x)
        return self.fc_out(self.norm_out(x))

    def loss(self, features: Features, obs: Observation, target: ActionTarget) -> HeadLoss:
        target.check(self.horizon, self.action_dim)
        return l1_regression_loss(self.predict(features), target)

    @torch.no_grad()
    def sample(
        self,
        features: Features,
        obs: Observation,
        *,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        prefix_actions: Tensor | None = None,
        prefix_weights: Tensor | None = None,
    ) -> ActionChunk:
        """Deterministic regression: ``noise``/``generator``/prefix arguments are not used."""
        return ActionChunk(actions=self.predict(features), normalized=True)
