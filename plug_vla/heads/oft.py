"""OpenVLA-OFT style head: parallel decoding of a whole action chunk with an L1 loss.

Learned action queries (one per chunk step, or one per step x action dim as in OFT) run through a
small non-causal transformer decoder: self-attention among the queries, cross-attention to the
backbone's prefix tokens plus a state token. All H actions come out of ONE forward pass (no
autoregression, no denoising loop), which is why OFT is fast at inference. An MLP-ResNet (OFT's
``MLPResNet``: LayerNorm -> Linear -> ReLU, residual blocks, LayerNorm -> Linear) maps each step's
hidden state to the D-dim normalized action.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
from torch import Tensor, nn

from plug_vla.core.contracts import ActionChunk, ActionTarget, Features, HeadLoss, Observation
from plug_vla.heads.base import Head, HeadSpec, l1_regression_loss
from plug_vla.heads.blocks import apply_preset

PRESETS: dict[str, dict[str, Any]] = {
    "tiny": dict(hidden=32, n_layers=1, n_heads=2),  # unit tests
    "demo": dict(hidden=128, n_layers=2, n_heads=4),  # README demo on a 2-core CPU
    "base": dict(hidden=512, n_layers=4, n_heads=8),
}


@dataclass
class OFTHeadConfig:
    """``preset`` fills in fields the recipe leaves at their defaults (explicit keys win)."""

    preset: str | None = None
    horizon: int = 8
    hidden: int = 128
    n_layers: int = 2
    n_heads: int = 4
    mlp_resnet_blocks: int = 2
    # "step": H queries, each decoded to a D-dim action (cheaper); "step_dim": H*D queries whose
    # hidden states are concatenated per step before the MLP-ResNet (OpenVLA-OFT's layout).
    queries: Literal["step", "step_dim"] = "step_dim"
    use_state_token: bool = True  # obs.state as one extra cross-attention token
    dropout: float = 0.0

    def __post_init__(self) -> None:
        apply_preset(self, PRESETS)


class MLPResNetBlock(nn.Module):
    """OFT's residual block: x + ReLU(Linear(LayerNorm(x)))."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x: Tensor) -> Tensor:
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    """OFT's action MLP: LayerNorm -> Linear -> ReLU -> blocks -> LayerNorm -> Linear."""

    def __init__(self, num_blocks: int, input_dim: int, hidden_dim: int, output_dim: int) -> None:
        super().__init__()
        self.inp = nn.Sequential(nn.LayerNorm(input_dim), nn.Linear(input_dim, hidden_dim), nn.ReLU())
        self.blocks = nn.ModuleList(MLPResNetBlock(hidden_dim) for _ in range(num_blocks))
        self.out = nn.Sequential(nn.LayerNorm(hidden_dim), nn.Linear(hidden_dim, output_dim))

    def forward(self, x: Tensor) -> Tensor:
        x = self.inp(x)
        for block in self.blocks:
            x = block(x)
        return self.out(x)


class OFTHead(Head):
    """Parallel-decoding L1 regression head (OpenVLA-OFT) over any backbone's prefix tokens."""

    Config: ClassVar[type] = OFTHeadConfig
    wants_layer_kv: ClassVar[bool] = False
    needs_fit: ClassVar[bool] = False

    def __init__(self, config: OFTHeadConfig, spec: HeadSpec, assets: Path | None = None) -> None:
        super().__init__(config, spec, assets)
        h, d = config.hidden, spec.action_dim
        if config.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {config.horizon}")
        if h % config.n_heads:
            raise ValueError(f"hidden ({h}) must be divisible by n_heads ({config.n_heads})")
        self.per_dim = config.queries == "step_dim"
        n_queries = config.horizon * (d if self.per_dim else 1)
        self.queries = nn.Parameter(torch.randn(n_queries, h) * 0.02)
        self.feature_proj = nn.Sequential(nn.LayerNorm(spec.feature_dim), nn.Linear(spec.feature_dim, h))
        self.state_proj: nn.Module | None = None
        self.embodiment_embed: nn.Embedding | None = None
        if config.use_state_token:
            # OFT's proprio projector: a 2-layer MLP into the model width.
            self.state_proj = nn.Sequential(nn.Linear(spec.state_dim, h), nn.GELU(), nn.Linear(h, h))
            if spec.num_embodiments > 1:
                self.embodiment_embed = nn.Embedding(spec.num_embodiments, h)
        layer = nn.TransformerDecoderLayer(
            d_model=h,
            nhead=config.n_heads,
            dim_feedforward=4 * h,
            dropout=config.dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.decoder = nn.TransformerDecoder(layer, num_layers=config.n_layers, norm=nn.LayerNorm(h))
        self.action_mlp = MLPResNet(config.mlp_resnet_blocks, h * (d if self.per_dim else 1), h, d)

    def _memory(self, features: Features, obs: Observation) -> tuple[Tensor, Tensor]:
        """Cross-attention keys: projected prefix tokens (+ state token) and their padding mask."""
        mem = self.feature_proj(features.tokens)
        pad = ~features.mask
        if self.state_proj is not None:
            dtype = mem.dtype
            state = self.state_proj(obs.state.to(dtype))
            if self.embodiment_embed is not None and obs.embodiment_id is not None:
                state = state + self.embodiment_embed(obs.embodiment_id)
            mem = torch.cat([mem, state.unsqueeze(1)], dim=1)
            pad = torch.cat([pad, torch.zeros_like(pad[:, :1])], dim=1)
        return mem, pad

    def predict(self, features: Features, obs: Observation) -> Tensor:
        """(B, H, D) normalized actions in one parallel decoder pass."""
        mem, pad = self._memory(features, obs)
        b = mem.shape[0]
        q = self.queries.to(mem.dtype).unsqueeze(0).expand(b, -1, -1)
        hidden = self.decoder(q, mem, memory_key_padding_mask=pad)  # no tgt mask: non-causal
        hidden = hidden.reshape(b, self.horizon, -1)  # step_dim: (B, H, D * hidden)
        return self.action_mlp(hidden)

    def accel_parts(self) -> dict[str, Any]:
        """The whole head is one parallel decoder pass (``predict``): static for a given batch."""
        from plug_vla.core.accel_parts import AccelPart

        return {"decode": AccelPart(self, "predict", static=True)}

    def loss(self, features: Features, obs: Observation, target: ActionTarget) -> HeadLoss:
        target.check(self.horizon, self.action_dim)
        return l1_regression_loss(self.predict(features, obs), target)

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
        return ActionChunk(actions=self.predict(features, obs), normalized=True)
