"""Attention arithmetic that more than one component computes (G0Tiny's VLM and its action expert).

Components stay blind to each other, so what both sides of one network must compute identically
lives here, below them: one definition of RoPE and of the soft-capped attention, not one per side.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def rope_cos_sin(pos: Tensor, head_dim: int, base: float) -> tuple[Tensor, Tensor]:
    """(B, L) positions -> (B, L, head_dim) float32 cos/sin, frequencies ``base^(-2i/d)`` (Llama order)."""
    inv = 1.0 / (
        base ** (torch.arange(0, head_dim, 2, dtype=torch.int64, device=pos.device).float() / head_dim)
    )
    freqs = (inv[None, :, None].expand(pos.shape[0], -1, 1) @ pos[:, None, :].float()).transpose(1, 2)
    emb = torch.cat((freqs, freqs), dim=-1)
    return emb.cos(), emb.sin()


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate-half RoPE of (B, heads, L, D) with (B, L, D) cos/sin; the result keeps x's dtype."""
    c, s = cos[:, None].to(x.dtype), sin[:, None].to(x.dtype)
    half = x.shape[-1] // 2
    return x * c + torch.cat((-x[..., half:], x[..., :half]), dim=-1) * s


def softcap_attention(q: Tensor, k: Tensor, v: Tensor, add_mask: Tensor, cap: float) -> Tensor:
    """(B, h, Lq, D) queries over (B, h, Lk, D) keys: ``softmax(tanh(q k^T / sqrt(D) / cap) * cap + mask)``
    with the softmax in float32, times v. ``add_mask`` is additive, broadcastable to (B, h, Lq, Lk)."""
    w = torch.matmul(q, k.transpose(2, 3)) / math.sqrt(q.shape[-1])
    w = torch.tanh(w / cap) * cap
    return torch.matmul(F.softmax(w + add_mask, dim=-1, dtype=torch.float32).to(q.dtype), v)
