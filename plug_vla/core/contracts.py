"""Typed, frozen contracts that cross every stage boundary.

dataset row / sim obs --Embodiment.encode--> Observation (+ ActionTarget)
Observation --Backbone.encode--> Features
Features --Head.loss / Head.sample--> ActionChunk --Embodiment.decode--> env action

No dict of dataset keys ever reaches a backbone or a head: that is the embodiment's job. Shapes
are in the annotations (B batch, N tokens, C channels, H horizon, D action dim, S state dim).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

import torch
from torch import Tensor


class ContractError(ValueError):
    """A shape or key mismatch between two stages, found when a policy is built or a batch crosses."""


@dataclass(frozen=True)
class CameraSpec:
    """One camera slot of an embodiment: slot name, dataset key and the stored image shape."""

    name: str
    key: str
    shape: tuple[int, int, int]  # (C, H, W) as the dataset stores it
    optional: bool = False  # may be missing (masked) at train or run time


@dataclass(frozen=True)
class Schema:
    """What an embodiment promises to deliver to the model."""

    cameras: tuple[CameraSpec, ...]
    state_dim: int
    action_dim: int
    embodiment_id: int = 0

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def camera(self, name: str) -> CameraSpec:
        for c in self.cameras:
            if c.name == name:
                return c
        raise ContractError(f"camera {name!r} is not in the schema (cameras: {', '.join(self.camera_names)})")


@dataclass(frozen=True)
class Observation:
    """A batch of model inputs, already mapped from dataset keys to slots and normalized.

    images: camera name -> (B, 3, H, W) uint8 (kept uint8 until the backbone, which owns resizing
    and normalization). image_masks: camera name -> (B,) bool, True where the image is real.
    state: (B, S) float, normalized. instruction: B strings.
    """

    images: dict[str, Tensor]
    image_masks: dict[str, Tensor]
    state: Tensor
    instruction: tuple[str, ...]
    embodiment_id: Tensor | None = None  # (B,) long, for multi-embodiment heads
    episode_index: Tensor | None = None  # (B,) long, for logging (NaN guards name the episodes)

    @property
    def batch_size(self) -> int:
        return int(self.state.shape[0])

    @property
    def device(self) -> torch.device:
        return self.state.device

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> Observation:
        return replace(
            self,
            images={k: v.to(device, non_blocking=True) for k, v in self.images.items()},
            image_masks={k: v.to(device, non_blocking=True) for k, v in self.image_masks.items()},
            state=self.state.to(device, dtype=dtype or self.state.dtype, non_blocking=True),
            embodiment_id=None if self.embodiment_id is None else self.embodiment_id.to(device),
            episode_index=None if self.episode_index is None else self.episode_index.to(device),
        )

    def check(self, schema: Schema) -> None:
        """Raise a ContractError naming the camera/key and both shapes on any mismatch."""
        b = self.batch_size
        if self.state.ndim != 2 or self.state.shape[1] != schema.state_dim:
            raise ContractError(
                f"observation state: expected (B, {schema.state_dim}), got {tuple(self.state.shape)}"
            )
        if len(self.instruction) != b:
            raise ContractError(f"observation instruction: expected {b} strings, got {len(self.instruction)}")
        for cam in schema.cameras:
            if cam.name not in self.images:
                if cam.optional:
                    continue
                raise ContractError(
                    f"observation is missing camera {cam.name!r} (dataset key {cam.key!r}); "
                    f"has: {', '.join(self.images) or '(none)'}"
                )
            img = self.images[cam.name]
            want = (b, *cam.shape)
            if tuple(img.shape) != want:
                raise ContractError(
                    f"camera {cam.name!r} ({cam.key}): expected shape {want}, got {tuple(img.shape)}"
                )
            if img.dtype != torch.uint8:
                raise ContractError(f"camera {cam.name!r}: expected uint8 images, got {img.dtype}")
        extra = set(self.images) - set(schema.camera_names)
        if extra:
            raise ContractError(f"observation has cameras the schema does not declare: {sorted(extra)}")


@dataclass(frozen=True)
class ActionTarget:
    """Training targets: normalized action chunks plus which steps/dims are real."""

    actions: Tensor  # (B, H, D) normalized
    is_pad: Tensor  # (B, H) bool: True beyond the end of the episode
    dim_mask: Tensor | None = None  # (B, D) bool: False for dims padded for multi-embodiment

    def check(self, horizon: int, action_dim: int) -> None:
        if self.actions.ndim != 3 or tuple(self.actions.shape[1:]) != (horizon, action_dim):
            raise ContractError(
                f"action target: expected (B, {horizon}, {action_dim}), got {tuple(self.actions.shape)}"
            )

    def to(self, device: torch.device | str) -> ActionTarget:
        return replace(
            self,
            actions=self.actions.to(device, non_blocking=True),
            is_pad=self.is_pad.to(device, non_blocking=True),
            dim_mask=None if self.dim_mask is None else self.dim_mask.to(device),
        )


@dataclass(frozen=True)
class Features:
    """What a backbone hands to a head.

    tokens: (B, N, C) prefix embeddings, mask: (B, N) bool (True = valid).
    layer_kv: per exposed layer, the prefix's (key, value) tensors (B, heads, N, head_dim), for
    experts that attend layer-wise (pi0 / SmolVLA style); empty when the backbone doesn't expose them.
    layers: hidden states of the exposed layers (each (B, N, C_l)), for heads reading a mid layer.
    lm: a handle to the backbone's language model for token heads (FAST), else None.
    cache: backbone-owned prefix cache (e.g. transformers past_key_values) reused across decode steps.
    """

    tokens: Tensor
    mask: Tensor
    layers: tuple[Tensor, ...] = ()
    layer_kv: tuple[tuple[Tensor, Tensor], ...] = ()
    lm: Any = None
    cache: Any = None
    extras: dict[str, Tensor] = field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        return int(self.tokens.shape[0])

    @property
    def dim(self) -> int:
        return int(self.tokens.shape[-1])

    def check(self, feature_dim: int) -> None:
        if self.tokens.ndim != 3 or self.tokens.shape[-1] != feature_dim:
            raise ContractError(f"features: expected (B, N, {feature_dim}), got {tuple(self.tokens.shape)}")
        if tuple(self.mask.shape) != tuple(self.tokens.shape[:2]) or self.mask.dtype != torch.bool:
            raise ContractError(
                f"features mask: expected bool {tuple(self.tokens.shape[:2])}, got "
                f"{self.mask.dtype} {tuple(self.mask.shape)}"
            )


@dataclass(frozen=True)
class ActionChunk:
    """H actions of D dims per batch item; ``normalized`` says whether the embodiment must unnormalize."""

    actions: Tensor  # (B, H, D)
    normalized: bool = True
    valid: Tensor | None = None  # (B,) bool: False where a token head failed to decode

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[1])


@dataclass(frozen=True)
class HeadLoss:
    loss: Tensor
    metrics: dict[str, Tensor] = field(default_factory=dict)


def contract_fields(cls: type) -> list[str]:
    return [f.name for f in fields(cls)]


def split_cotrain_batch(batch: Mapping[str, Any]) -> tuple[Mapping[str, Any], Mapping[str, Any] | None]:
    """A training batch -> (action batch, VLM batch or None); plain batches pass through.

    The layout of a co-training batch (``{"vla": ..., "vlm": ...}``, the data module's combined
    loader) is a contract between the data and the policy, so it is written down here, where both read it.
    """
    if "vla" in batch and isinstance(batch["vla"], Mapping):
        return batch["vla"], batch.get("vlm")
    return batch, None
