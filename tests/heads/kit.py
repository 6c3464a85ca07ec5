"""Shared inputs for the head tests: random Features, Observation, smooth action chunks.

Only the generic contract (contracts.py + HeadSpec) is used, so any registered head can be built
here from its ``tiny`` preset.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from plug_vla.core.config import bind
from plug_vla.core.contracts import ActionTarget, Features, Observation
from plug_vla.core.registry import HEADS
from plug_vla.heads.base import Head, HeadSpec

# 2 backbone layers exposing K/V with 2 heads x 8 dims (kv width 16), 32-wide tokens
SPEC = HeadSpec(
    feature_dim=32,
    action_dim=4,
    state_dim=5,
    num_embodiments=3,
    backbone_has_lm=False,
    backbone_layers=2,
    backbone_kv_dim=16,
)
TOKENS = 6


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def make_features(b: int, spec: HeadSpec = SPEC, seed: int = 0, requires_grad: bool = False) -> Features:
    """Random prefix features; the last token of item 1 is padding."""
    g = gen(seed)
    tokens = torch.randn(b, TOKENS, spec.feature_dim, generator=g)
    mask = torch.ones(b, TOKENS, dtype=torch.bool)
    if b > 1:
        mask[1, -1] = False
    layers = tuple(
        torch.randn(b, TOKENS, spec.feature_dim, generator=g) for _ in range(max(spec.backbone_layers, 1))
    )
    kv_heads = 2
    hd = max(spec.backbone_kv_dim // kv_heads, 1)
    layer_kv = tuple(
        (torch.randn(b, kv_heads, TOKENS, hd, generator=g), torch.randn(b, kv_heads, TOKENS, hd, generator=g))
        for _ in range(spec.backbone_layers)
    )
    if requires_grad:
        tokens.requires_grad_(True)
    # in-prompt action tokens (qwen3_vl action_tokens: 8, read by starvla_oft): 8 rows of the prefix
    # plus a per-position code (placeholders differ by position), so gradients reach Features.tokens
    queries = tokens[:, torch.arange(8) % TOKENS] + torch.randn(8, spec.feature_dim, generator=g)
    return Features(
        tokens=tokens, mask=mask, layers=layers, layer_kv=layer_kv, extras={"action_queries": queries}
    )


def make_obs(b: int, spec: HeadSpec = SPEC, seed: int = 1, state: Tensor | None = None) -> Observation:
    g = gen(seed)
    return Observation(
        images={"front": torch.randint(0, 256, (b, 3, 8, 8), generator=g, dtype=torch.uint8)},
        image_masks={"front": torch.ones(b, dtype=torch.bool)},
        state=torch.randn(b, spec.state_dim, generator=g) if state is None else state,
        instruction=tuple("pick up the cube" for _ in range(b)),
        embodiment_id=torch.arange(b) % spec.num_embodiments,
    )


def smooth_chunks(n: int, horizon: int, dim: int, seed: int = 2) -> Tensor:
    """Normalized-looking chunks (roughly in [-1, 1]): a few low-frequency sinusoids per dim."""
    g = gen(seed)
    t = torch.linspace(0.0, 1.0, horizon).view(1, horizon, 1)
    amp = torch.rand(n, 1, dim, 3, generator=g) * 0.5
    freq = torch.rand(n, 1, dim, 3, generator=g) * 1.5
    phase = torch.rand(n, 1, dim, 3, generator=g) * 2 * math.pi
    x = (amp * torch.sin(2 * math.pi * freq * t.unsqueeze(-1) + phase)).sum(-1)
    return x.clamp(-1.0, 1.0)


def make_target(b: int, horizon: int, spec: HeadSpec = SPEC, seed: int = 3) -> ActionTarget:
    """Smooth chunks; the last step of item 0 is padding and item 1's last dim is a padded dim."""
    actions = smooth_chunks(b, horizon, spec.action_dim, seed=seed)
    is_pad = torch.zeros(b, horizon, dtype=torch.bool)
    is_pad[0, -1] = True
    dim_mask = torch.ones(b, spec.action_dim, dtype=torch.bool)
    if b > 1:
        dim_mask[1, -1] = False
    return ActionTarget(actions=actions, is_pad=is_pad, dim_mask=dim_mask)


def build_head(name: str, spec: HeadSpec = SPEC, seed: int = 0, **overrides: Any) -> Head:
    """A registered head from its ``tiny`` preset; heads that need fitting are fitted on smooth chunks."""
    cls = HEADS.get(name)
    cfg = bind(cls.Config, {"preset": "tiny", **overrides}, where=f"head.{name}")
    torch.manual_seed(seed)
    head = cls(cfg, spec)
    if getattr(cls, "needs_fit", False):
        head.fit(smooth_chunks(512, head.horizon, spec.action_dim, seed=11))
    return head
