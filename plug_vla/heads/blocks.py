"""Small building blocks shared by the transformer heads (FAST decoder, flow expert, GR00T DiT).

The one idea that matters here: attention takes its keys/values as *arguments*, and the K/V
projection is its own module (``KVProjection``). A head can therefore project a fixed prefix once
per prediction and reuse the result at every decoding / denoising step, and a test can count the
projection's calls with a forward hook.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class RMSNorm(nn.Module):
    """Llama's RMSNorm: normalized in float32, cast back, then scaled (transformers' LlamaRMSNorm)."""

    def __init__(self, dim: int, eps: float) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        h = x.float()
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)
        return self.weight * h.to(x.dtype)


def apply_preset(cfg: Any, presets: Mapping[str, Mapping[str, Any]]) -> None:
    """Fill a config dataclass from ``presets[cfg.preset]`` (call from ``__post_init__``).

    A field still at its dataclass default takes the preset's value; a field given a non-default
    value keeps it, so ``{preset: tiny, horizon: 16}`` means "tiny, but 16 steps". (An explicit value
    equal to the default is indistinguishable from no value and therefore loses to the preset.)
    """
    name = getattr(cfg, "preset", None)
    if name is None:
        return
    if name not in presets:
        raise ValueError(f"unknown preset {name!r}; presets: {', '.join(presets)}")
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    for key, value in presets[name].items():
        if key not in fields:
            raise ValueError(f"preset {name!r} sets unknown field {key!r}")
        f = fields[key]
        default = f.default if f.default is not dataclasses.MISSING else None
        if f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        if getattr(cfg, key) == default:
            object.__setattr__(cfg, key, value)


def sinusoidal(t: Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> Tensor:
    """Sine-cosine code of a scalar per item (``t`` of any shape -> ``(*t.shape, dim)``).

    Periods span [min_period, max_period] geometrically; openpi's defaults suit t in [0, 1].
    """
    half = dim // 2
    frac = torch.linspace(0.0, 1.0, half, device=t.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** frac
    ang = t.float().unsqueeze(-1) * (2.0 * math.pi / period)
    out = torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)
    if dim % 2:
        out = F.pad(out, (0, 1))
    return out


class MLP(nn.Module):
    """Two-layer GELU feed-forward block."""

    def __init__(self, dim: int, hidden: int, out_dim: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, out_dim or dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class KVProjection(nn.Module):
    """Context (B, N, C_in) -> keys and values (B, heads, N, head_dim), with an optional pre-norm.

    Kept separate from ``Attention`` so a fixed context is projected once and the result cached.
    """

    def __init__(self, in_dim: int, heads: int, head_dim: int, norm: bool = False) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.norm = nn.LayerNorm(in_dim) if norm else nn.Identity()
        self.proj = nn.Linear(in_dim, 2 * heads * head_dim)

    def forward(self, ctx: Tensor) -> tuple[Tensor, Tensor]:
        b, n, _ = ctx.shape
        ctx = ctx.to(self.proj.weight.dtype)
        kv = self.proj(self.norm(ctx)).view(b, n, 2, self.heads, self.head_dim)
        return kv[:, :, 0].transpose(1, 2), kv[:, :, 1].transpose(1, 2)


class Attention(nn.Module):
    """Multi-head attention over keys/values handed in by the caller (self-, cross- or joint).

    ``mask`` is bool, True = may attend, broadcastable to (B, 1, Lq, Lk). A query row with no key
    allowed (a batch item whose context is all padding) attends to everything instead of giving NaN.
    """

    def __init__(self, dim: int, heads: int, head_dim: int) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.q = nn.Linear(dim, heads * head_dim)
        self.out = nn.Linear(heads * head_dim, dim)

    def queries(self, x: Tensor) -> Tensor:
        b, n, _ = x.shape
        return self.q(x).view(b, n, self.heads, self.head_dim).transpose(1, 2)

    def forward(self, x: Tensor, k: Tensor, v: Tensor, mask: Tensor | None = None) -> Tensor:
        q = self.queries(x)
        if mask is not None:
            if mask.ndim == 3:
                mask = mask.unsqueeze(1)
            mask = mask | ~mask.any(dim=-1, keepdim=True)
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        b, _, n, _ = o.shape
        return self.out(o.transpose(1, 2).reshape(b, n, self.heads * self.head_dim))


def key_mask(mask: Tensor) -> Tensor:
    """(B, N) bool valid-token mask -> (B, 1, 1, N) attention mask over keys."""
    return mask[:, None, None, :]


def beta_sample(shape: tuple[int, ...], alpha: float, beta: float, device: torch.device) -> Tensor:
    """Beta(alpha, beta) samples from the global RNG (training timesteps; seeded by the trainer)."""
    dist = torch.distributions.Beta(
        torch.tensor(alpha, device=device, dtype=torch.float32),
        torch.tensor(beta, device=device, dtype=torch.float32),
    )
    return dist.sample(shape)


def as_step_weights(weights: Tensor, batch: int, horizon: int) -> Tensor:
    """Inpainting weights given as (H,), (B, H) or (B, H, D) -> broadcastable (B, H, 1|D) in [0, 1]."""
    w = weights.float()
    if w.ndim == 1:
        w = w.view(1, -1, 1).expand(batch, -1, -1)
    elif w.ndim == 2:
        w = w.unsqueeze(-1)
    if w.shape[1] != horizon:
        raise ValueError(f"prefix_weights cover {w.shape[1]} steps, the chunk has {horizon}")
    return w.clamp(0.0, 1.0)
