"""The head contract: features (+ state) in, a normalized action chunk out; a loss for training."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from plug_vla.core.contracts import ActionChunk, ActionTarget, Features, HeadLoss, Observation


@dataclass(frozen=True)
class HeadSpec:
    """What the policy builder tells a head about its neighbours (never dataset keys)."""

    feature_dim: int
    action_dim: int
    state_dim: int
    num_embodiments: int = 1
    backbone_has_lm: bool = False
    backbone_layers: int = 0  # layers whose K/V the backbone can expose (layer-wise experts)
    backbone_kv_dim: int = 0  # K/V width per layer when exposed (heads x head_dim)


class Head(nn.Module):
    """Base class: subclasses set ``Config`` (with a ``horizon`` field) and implement loss/sample.

    Constructed as ``cls(config, spec, assets=None)``; ``assets`` is the head's folder inside a
    saved policy directory (e.g. the FAST tokenizer).
    """

    Config: ClassVar[type]
    wants_layer_kv: ClassVar[bool] = False  # ask the backbone for per-layer prefix K/V
    needs_fit: ClassVar[bool] = False  # e.g. FAST: fit a tokenizer on the dataset's action chunks

    def __init__(self, config: Any, spec: HeadSpec, assets: Path | None = None) -> None:
        super().__init__()
        self.config = config
        self.spec = spec

    @property
    def horizon(self) -> int:
        return int(self.config.horizon)

    @property
    def action_dim(self) -> int:
        return self.spec.action_dim

    def loss(self, features: Features, obs: Observation, target: ActionTarget) -> HeadLoss:
        raise NotImplementedError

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
        """Predict a chunk. ``prefix_actions``/``prefix_weights`` (B, H, D)/(H,) let flow heads
        inpaint the overlap with the previous chunk (real-time chunking); others may ignore them."""
        raise NotImplementedError

    def accel_parts(self) -> dict[str, Any]:
        """The methods ``sample`` runs that the generic fast path may compile in place, as
        ``plug_vla.core.accel_parts.AccelPart`` by name; default: the child modules, not static."""
        from plug_vla.core.accel_parts import child_parts

        return child_parts(self)

    def fit(self, action_chunks: Tensor) -> None:
        """Fit data-dependent parts (only when ``needs_fit``) on normalized chunks (N, H, D)."""

    def save_assets(self, path: Path) -> None:
        """Write non-weight state (tokenizers) into the policy directory."""


def masked_mean(x: Tensor, target: ActionTarget) -> Tensor:
    """Mean of a per-element loss (B, H, D) over real steps and real dims only."""
    w = (~target.is_pad).unsqueeze(-1).to(x.dtype)
    if target.dim_mask is not None:
        w = w * target.dim_mask.unsqueeze(1).to(x.dtype)
    w = w.expand_as(x)
    return (x * w).sum() / w.sum().clamp_min(1.0)


def l1_regression_loss(pred: Tensor, target: ActionTarget) -> HeadLoss:
    """L1 on normalized actions over real steps and dims (OFT's and StarVLA's loss), MSE as a metric."""
    err = (pred - target.actions.to(pred.dtype)).abs()
    loss = masked_mean(err, target)
    with torch.no_grad():
        mse = masked_mean(err.square(), target)
    return HeadLoss(loss=loss, metrics={"l1": loss.detach(), "mse": mse})
