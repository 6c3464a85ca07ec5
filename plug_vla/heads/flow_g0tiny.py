"""The flow head's ``pattern: g0tiny``: GalaxeaVLA G0Tiny's action expert (GalaxeaZero), exactly.

Kept out of ``flow.py`` because little of it is shared with the other patterns: G0Tiny routes the state
through the EXPERT (not the VLM), soft-caps every attention, uses fixed positions, its own time code and
flow direction and a two-layer decoder. ``flow.FlowHead`` builds a ``G0TinyExpert`` for this pattern and
calls ``context`` / ``velocity`` / ``flow_sample`` / ``flow_loss``.

The network (GalaxeaZero at GalaxeaVLA 55d09c8, read from the reference, none of its code copied):

- Every one of the expert's layers is one joint attention with the backbone's layer of the same index:
  the queries of the proprio token (position 1) and the action tokens (positions 2..H+1) attend to the
  prefix's keys/values of that layer (``Features.layer_kv``: after RoPE, the backbone's own k/v
  projections; valid prefix tokens only), the proprio token to itself, the action tokens to the proprio
  token and to all action tokens (bidirectional). The prefix never attends to the suffix, so the
  backbone computes its part alone (``smolvlm`` with ``prefix: g0tiny``).
- Attention logits ``q k^T / sqrt(d)`` are soft-capped ``tanh(x / 50) * 50`` before the mask, softmax in
  float32; grouped-query attention (``kv_heads``); RoPE base ``rope_base`` (100000) with rotate-half.
- The proprio token is ``proprio_encoder(state) * sqrt(width)`` and runs through the same layers as the
  actions (GalaxeaVLA ties its proprio mixture to the action mixture); its K/V are computed once per
  prediction with the prefix's (``G0TinyContext``) and reused by every denoising step.
- Actions: ``linear_3(silu(linear_2([time code, linear_1(x_t)])))`` times sqrt(width); the time code is
  [sin, cos] of ``t * exp(-log(10000) * i / (width/2 - 1))``. Output: final RMSNorm, then
  ``Linear + SiLU``, then ``Linear(width, action_dim)`` (``decoder_layers: 2``).
- Flow: ``x_t = (1 - (1 - time_min) t) noise + t a``, target ``a - (1 - time_min) noise``; training
  ``t = (1 - time_min) (1 - Beta(1.5, 1))``; inference Euler from t = 0 (noise) to 1 in ``num_steps``,
  the time accumulated in float32 as the reference does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from plug_vla.core.attention import apply_rope, rope_cos_sin, softcap_attention
from plug_vla.heads.blocks import RMSNorm

SOFTCAP = 50.0


def additive_mask(valid: Tensor, dtype: torch.dtype) -> Tensor:
    """(B, N) bool -> (B, 1, 1, N): 0 where a key may be attended to, the dtype's lowest value elsewhere
    (not -inf: a query with no valid key then averages instead of producing NaN, as the reference)."""
    low = torch.finfo(dtype).min
    return torch.zeros(valid.shape, dtype=dtype, device=valid.device).masked_fill(~valid, low)[:, None, None]


def repeat_heads(x: Tensor, heads: int) -> Tensor:
    """(B, kv_heads, N, D) -> (B, heads, N, D): query head j reads K/V head j // (heads / kv_heads)."""
    return x.repeat_interleave(heads // x.shape[1], dim=1)


class _Attention(nn.Module):
    """q/k/v/o projections of one expert layer (no biases), named as GalaxeaVLA names them."""

    def __init__(self, width: int, heads: int, kv_heads: int, head_dim: int) -> None:
        super().__init__()
        self.heads, self.kv_heads, self.head_dim = heads, kv_heads, head_dim
        self.q_proj = nn.Linear(width, heads * head_dim, bias=False)
        self.k_proj = nn.Linear(width, kv_heads * head_dim, bias=False)
        self.v_proj = nn.Linear(width, kv_heads * head_dim, bias=False)
        self.o_proj = nn.Linear(heads * head_dim, width, bias=False)


class _MLP(nn.Module):
    def __init__(self, width: int, hidden: int) -> None:
        super().__init__()
        self.gate_proj = nn.Linear(width, hidden, bias=False)
        self.up_proj = nn.Linear(width, hidden, bias=False)
        self.down_proj = nn.Linear(hidden, width, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class G0TinyLayer(nn.Module):
    """One expert layer: RMSNorm, joint soft-capped attention, residual, RMSNorm, SwiGLU, residual."""

    def __init__(
        self, width: int, heads: int, kv_heads: int, head_dim: int, mlp_dim: int, eps: float
    ) -> None:
        super().__init__()
        self.input_layernorm = RMSNorm(width, eps)
        self.self_attn = _Attention(width, heads, kv_heads, head_dim)
        self.post_attention_layernorm = RMSNorm(width, eps)
        self.mlp = _MLP(width, mlp_dim)

    def forward(
        self,
        x: Tensor,
        cos_sin: tuple[Tensor, Tensor],
        context: list[tuple[Tensor, Tensor]],
        add_mask: Tensor,
    ) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """x (B, L, width) attends to [*context, its own tokens]; returns the new x and its own (k, v)
        (B, kv_heads, L, head_dim), keys after RoPE (what the next step caches)."""
        a = self.self_attn
        b, n = x.shape[:2]
        h = self.input_layernorm(x)
        q = a.q_proj(h).view(b, n, a.heads, a.head_dim).transpose(1, 2)
        k = a.k_proj(h).view(b, n, a.kv_heads, a.head_dim).transpose(1, 2)
        v = a.v_proj(h).view(b, n, a.kv_heads, a.head_dim).transpose(1, 2)
        k = apply_rope(k, *cos_sin)
        q = apply_rope(q, *cos_sin)
        keys = torch.cat([*(c[0].to(k.dtype) for c in context), k], dim=2)
        values = torch.cat([*(c[1].to(v.dtype) for c in context), v], dim=2)
        o = softcap_attention(
            q, repeat_heads(keys, a.heads), repeat_heads(values, a.heads), add_mask, SOFTCAP
        )
        x = x + a.o_proj(o.transpose(1, 2).reshape(b, n, a.heads * a.head_dim))
        x = x + self.mlp(self.post_attention_layernorm(x))
        return x, (k, v)


class ActionEncoder(nn.Module):
    """[time code, linear_1(actions)] -> linear_2 -> SiLU -> linear_3 (pi0's action-time MLP, time first)."""

    def __init__(self, action_dim: int, width: int) -> None:
        super().__init__()
        self.linear_1 = nn.Linear(action_dim, width)
        self.linear_2 = nn.Linear(2 * width, width)
        self.linear_3 = nn.Linear(width, width)

    def forward(self, actions: Tensor, time_code: Tensor) -> Tensor:
        a = self.linear_1(actions)
        a = torch.cat([time_code[:, None].expand(-1, a.shape[1], -1).to(a.dtype), a], dim=-1)
        return self.linear_3(F.silu(self.linear_2(a)))


class ActionDecoder(nn.Module):
    """``layers - 1`` x (Linear + SiLU), then Linear(width, action_dim); keys ``proj.0.0``, ..., ``proj.N``."""

    def __init__(self, width: int, action_dim: int, layers: int) -> None:
        super().__init__()
        blocks: list[nn.Module] = [
            nn.Sequential(nn.Linear(width, width), nn.SiLU()) for _ in range(layers - 1)
        ]
        self.proj = nn.Sequential(*blocks, nn.Linear(width, action_dim))

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x)


def time_code(t: Tensor, dim: int, max_period: float = 10_000.0) -> Tensor:
    """[sin, cos] of ``t * exp(-log(max_period) * i / (dim/2 - 1))``, in t's dtype (GalaxeaZero's)."""
    half = dim // 2
    step = math.log(max_period) / (half - 1)
    freqs = torch.exp(torch.arange(half, device=t.device, dtype=t.dtype) * -step)
    ang = t[:, None] * freqs[None, :]
    return torch.cat((ang.sin(), ang.cos()), dim=-1)


@dataclass
class G0TinyContext:
    """What every denoising step reuses: per layer the prefix K/V and the proprio token's K/V, and the
    additive mask over [prefix, proprio, actions] keys."""

    prefix_kv: list[tuple[Tensor, Tensor]]
    proprio_kv: list[tuple[Tensor, Tensor]]
    action_mask: Tensor


class G0TinyExpert(nn.Module):
    """GalaxeaZero's proprio/action expert over the backbone's per-layer prefix K/V (module docstring)."""

    def __init__(self, cfg: Any, action_dim: int, state_dim: int) -> None:
        super().__init__()
        w = cfg.width
        self.width, self.horizon = w, cfg.horizon
        self.heads, self.kv_heads, self.head_dim = cfg.heads, cfg.kv_heads, cfg.head_dim
        self.rope_base, self.num_steps, self.time_min = cfg.rope_base, cfg.num_steps, cfg.time_min
        self.time_alpha, self.time_beta = cfg.time_alpha, cfg.time_beta
        self.layers = nn.ModuleList(
            [
                G0TinyLayer(w, cfg.heads, cfg.kv_heads, cfg.head_dim, cfg.mlp_dim, cfg.norm_eps)
                for _ in range(cfg.depth)
            ]
        )
        self.norm = RMSNorm(w, cfg.norm_eps)
        self.proprio_encoder = nn.Linear(state_dim, w)
        self.action_encoder = ActionEncoder(action_dim, w)
        self.action_decoder = ActionDecoder(w, action_dim, cfg.decoder_layers)

    def _scale(self, x: Tensor) -> Tensor:
        return x * torch.tensor(self.width**0.5, dtype=x.dtype, device=x.device)

    def context(
        self, layer_kv: tuple[tuple[Tensor, Tensor], ...], prefix_valid: Tensor, state: Tensor
    ) -> G0TinyContext:
        """Run the proprio token (position 1) through every layer against the prefix; keep its K/V."""
        dt = self.proprio_encoder.weight.dtype
        b = state.shape[0]
        dev = state.device
        p = self._scale(self.proprio_encoder(state.to(dt))[:, None])
        prefix_valid = prefix_valid.to(dev, torch.bool)
        one = torch.ones(b, 1, dtype=torch.bool, device=dev)
        cs = rope_cos_sin(torch.ones(b, 1, dtype=torch.long, device=dev), self.head_dim, self.rope_base)
        mask = additive_mask(torch.cat([prefix_valid, one], 1), dt)
        prefix, proprio = [], []
        for layer, kv in zip(self.layers, layer_kv, strict=True):
            prefix.append(kv)
            p, own = layer(p, cs, [kv], mask)
            proprio.append(own)
        a_valid = torch.cat([prefix_valid, one, torch.ones(b, self.horizon, dtype=torch.bool, device=dev)], 1)
        return G0TinyContext(prefix, proprio, additive_mask(a_valid, dt))

    def velocity(self, x_t: Tensor, t: Tensor, ctx: G0TinyContext) -> Tensor:
        """Velocity (B, H, D) at noisy actions ``x_t`` and time ``t`` (B,), positions 2..H+1."""
        dt = self.action_encoder.linear_1.weight.dtype
        b, h = x_t.shape[:2]
        x = self._scale(self.action_encoder(x_t.to(dt), time_code(t.to(dt), self.width)))
        pos = torch.arange(2, h + 2, device=x.device)[None].expand(b, h)
        cs = rope_cos_sin(pos, self.head_dim, self.rope_base)
        mask = ctx.action_mask[..., : ctx.action_mask.shape[-1] - self.horizon + h]
        for layer, kv, pkv in zip(self.layers, ctx.prefix_kv, ctx.proprio_kv, strict=True):
            x, _ = layer(x, cs, [kv, pkv], mask)
        return self.action_decoder(self.norm(x))

    def flow_sample(
        self, noise: Tensor, ctx: G0TinyContext, prefix: Tensor | None = None, weights: Tensor | None = None
    ) -> Tensor:
        """Euler from t = 0 (noise) to 1; ``prefix``/``weights`` inpaint the chunk's start (real-time
        chunking: the velocity is blended toward the one that lands on the prefix at t = 1)."""
        x = noise.float().clone()
        b = x.shape[0]
        t = torch.zeros(b, device=x.device, dtype=torch.float32)
        step = 1.0 / self.num_steps
        for _ in range(self.num_steps):
            v = self.velocity(x, t, ctx).float()
            if prefix is not None and weights is not None:
                v = v + weights * ((prefix - x) / (1.0 - t.view(b, 1, 1)).clamp_min(1e-6) - v)
            x += step * v
            t += step
        return x

    def flow_loss_terms(
        self, actions: Tensor, ctx: G0TinyContext, t: Tensor | None = None, noise: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """(predicted velocity, target velocity) at t = (1 - time_min)(1 - Beta(alpha, beta)) (or the
        given ``t`` and ``noise``: tests compare with the reference's loss at fixed draws)."""
        from plug_vla.heads.blocks import beta_sample

        b = actions.shape[0]
        if t is None:
            z = beta_sample((b,), self.time_alpha, self.time_beta, actions.device)
            t = (1.0 - self.time_min) * (1.0 - z)
        if noise is None:
            noise = torch.randn_like(actions)
        tt = t.view(b, 1, 1).to(actions.dtype)
        x_t = (1.0 - (1.0 - self.time_min) * tt) * noise + tt * actions
        target = actions - (1.0 - self.time_min) * noise
        return self.velocity(x_t, t, ctx), target
