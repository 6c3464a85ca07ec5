"""A deliberately simple head: masked mean-pool of the prefix (+ state) -> MLP -> the whole chunk."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from plug_vla.core.contracts import ActionChunk, ActionTarget, Features, HeadLoss, Observation
from plug_vla.heads.base import Head, HeadSpec, masked_mean


@dataclass
class PooledMLPConfig:
    horizon: int = 8
    hidden: int = 256
    layers: int = 2
    loss: str = "l1"


class PooledMLPHead(Head):
    """Mean-pooled features and state through an MLP to H x D actions (L1 or MSE)."""

    Config = PooledMLPConfig

    def __init__(self, config: PooledMLPConfig, spec: HeadSpec, assets: Path | None = None) -> None:
        super().__init__(config, spec, assets)
        dims = [spec.feature_dim + spec.state_dim] + [config.hidden] * config.layers
        blocks: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            blocks += [nn.Linear(a, b), nn.GELU()]
        self.mlp = nn.Sequential(*blocks, nn.Linear(dims[-1], config.horizon * spec.action_dim))

    def _forward(self, features: Features, obs: Observation) -> Tensor:
        m = features.mask.unsqueeze(-1).to(features.tokens.dtype)
        pooled = (features.tokens * m).sum(1) / m.sum(1).clamp_min(1.0)
        x = torch.cat([pooled, obs.state.to(pooled.dtype)], -1)
        return self.mlp(x).view(-1, self.config.horizon, self.spec.action_dim)

    def loss(self, features: Features, obs: Observation, target: ActionTarget) -> HeadLoss:
        pred = self._forward(features, obs)
        err = (pred - target.actions).abs() if self.config.loss == "l1" else (pred - target.actions) ** 2
        return HeadLoss(masked_mean(err, target))

    def sample(self, features: Features, obs: Observation, **_: object) -> ActionChunk:
        return ActionChunk(self._forward(features, obs), normalized=True)
