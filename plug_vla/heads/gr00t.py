"""GR00T-style DiT flow head (GR00T N1.5 / N1.7 action head).

- Per-embodiment state encoder, action encoder and action decoder: each weight is a bank with one
  slot per embodiment id (``num_embodiments``, 32 in GR00T), picked per sample by
  ``obs.embodiment_id`` with a batched gather + ``baddbmm``, so one batch can mix robots.
- DiT blocks with AdaLN (shift / scale / gate from the timestep embedding); even blocks
  cross-attend to the backbone features, odd blocks self-attend over [state, action] tokens.
- Backbone features are LayerNorm'd (GR00T's ``vlln``); ``feature_layer`` reads a middle layer of
  ``Features.layers`` instead of the last (GR00T N1.7 uses LLM layer 12/16 and drops the rest).
- Flow matching in GR00T's convention: ``x_t = (1 - t) noise + t a``, velocity ``a - noise``, t=0 is
  noise; t drawn from Beta and squashed by ``noise_s``; 4 Euler steps from 0 to 1. The
  cross-attention K/V of the features are computed once per ``sample`` and reused at every step.
- Padded action dims (``target.dim_mask``) and padded steps are masked out of the loss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from plug_vla.core.contracts import ActionChunk, ActionTarget, ContractError, Features, HeadLoss, Observation
from plug_vla.heads.base import Head, HeadSpec, masked_mean
from plug_vla.heads.blocks import (
    MLP,
    Attention,
    KVProjection,
    apply_preset,
    as_step_weights,
    beta_sample,
    sinusoidal,
)

PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {"horizon": 8, "heads": 2, "head_dim": 16, "depth": 2, "hidden": 32, "num_embodiments": 4},
    # README demo on a 2-core CPU (plug_vla/recipes/head/gr00t.yaml): 128 wide, 4 blocks
    "demo": {"heads": 4, "head_dim": 32, "depth": 4, "hidden": 256, "num_embodiments": 4},
    # GR00T N1.5: 16 DiT blocks, 32 heads x 48 = 1536 wide, 16-step chunks
    "n1_5": {"horizon": 16, "heads": 32, "head_dim": 48, "depth": 16, "hidden": 1024, "num_embodiments": 32},
    # GR00T N1.7: 32 DiT blocks, 40-step chunks, features from a middle LLM layer
    "n1_7": {"horizon": 40, "heads": 32, "head_dim": 48, "depth": 32, "hidden": 1024, "num_embodiments": 32},
}


@dataclass
class Gr00tHeadConfig:
    preset: str | None = None
    horizon: int = 16
    heads: int = 32
    head_dim: int = 48  # DiT width = heads * head_dim
    depth: int = 16
    hidden: int = 1024  # hidden width of the per-embodiment encoders/decoder
    mlp_ratio: float = 4.0
    num_embodiments: int = 32
    num_steps: int = 4
    feature_layer: int | None = None  # index into Features.layers; None -> Features.tokens
    time_alpha: float = 1.5
    time_beta: float = 1.0
    noise_s: float = 0.999  # t = (noise_s - Beta) / noise_s, as GR00T samples it

    def __post_init__(self) -> None:
        apply_preset(self, PRESETS)


class CategoryLinear(nn.Module):
    """A bank of ``num_categories`` linear layers; each batch item uses the one its id picks."""

    def __init__(self, num_categories: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)
        self.weight = nn.Parameter(torch.empty(num_categories, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.zeros(num_categories, out_dim))

    def forward(self, x: Tensor, cat: Tensor) -> Tensor:
        """x (B, L, in), cat (B,) long -> (B, L, out)."""
        return torch.baddbmm(self.bias[cat].unsqueeze(1), x.to(self.weight.dtype), self.weight[cat])


class CategoryMLP(nn.Module):
    def __init__(self, num_categories: int, in_dim: int, hidden: int, out_dim: int) -> None:
        super().__init__()
        self.fc1 = CategoryLinear(num_categories, in_dim, hidden)
        self.fc2 = CategoryLinear(num_categories, hidden, out_dim)

    def forward(self, x: Tensor, cat: Tensor) -> Tensor:
        return self.fc2(F.relu(self.fc1(x, cat)), cat)


class ActionEncoder(nn.Module):
    """GR00T's multi-embodiment action encoder: W3(swish(W2([W1(x_t), tau(t)])))."""

    def __init__(self, num_categories: int, action_dim: int, width: int) -> None:
        super().__init__()
        self.w1 = CategoryLinear(num_categories, action_dim, width)
        self.w2 = CategoryLinear(num_categories, 2 * width, width)
        self.w3 = CategoryLinear(num_categories, width, width)

    def forward(self, x_t: Tensor, t: Tensor, cat: Tensor) -> Tensor:
        a = self.w1(x_t, cat)
        tau = sinusoidal(t, a.shape[-1]).to(a.dtype).unsqueeze(1).expand_as(a)
        return self.w3(F.silu(self.w2(torch.cat([a, tau], dim=-1), cat)), cat)


class _DiTBlock(nn.Module):
    """AdaLN transformer block; cross-attends to cached feature K/V or self-attends over the tokens."""

    def __init__(self, cross: bool, width: int, heads: int, head_dim: int, mlp: int, ctx_dim: int) -> None:
        super().__init__()
        self.cross = cross
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False)
        self.attn = Attention(width, heads, head_dim)
        self.kv = KVProjection(ctx_dim if cross else width, heads, head_dim)
        self.mlp = MLP(width, mlp)
        # zero-init modulation: starts as a plain pre-norm block (gates 1, scales 1, shifts 0)
        self.ada = nn.Linear(width, 6 * width)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def forward(
        self, x: Tensor, temb: Tensor, ctx_kv: tuple[Tensor, Tensor] | None, ctx_mask: Tensor
    ) -> Tensor:
        sh1, sc1, g1, sh2, sc2, g2 = self.ada(temb).unsqueeze(1).chunk(6, dim=-1)
        h = self.norm1(x) * (1 + sc1) + sh1
        if self.cross:
            assert ctx_kv is not None
            k, v = ctx_kv
            mask: Tensor | None = ctx_mask[:, None, None, :]
        else:
            k, v = self.kv(h)
            mask = None
        x = x + (1 + g1) * self.attn(h, k, v, mask)
        h = self.norm2(x) * (1 + sc2) + sh2
        return x + (1 + g2) * self.mlp(h)


class Gr00tHead(Head):
    """DiT flow head with per-embodiment encoders/decoder (GR00T N1.x)."""

    Config = Gr00tHeadConfig

    def __init__(self, config: Gr00tHeadConfig, spec: HeadSpec, assets: Path | None = None) -> None:
        super().__init__(config, spec, assets)
        c = config
        if spec.num_embodiments > c.num_embodiments:
            raise ContractError(
                f"gr00t head has {c.num_embodiments} embodiment slots, the policy declares {spec.num_embodiments}"
            )
        w = c.heads * c.head_dim
        self.width = w
        e = c.num_embodiments
        self.vlln = nn.LayerNorm(spec.feature_dim)
        self.state_encoder = CategoryMLP(e, spec.state_dim, c.hidden, w)
        self.action_encoder = ActionEncoder(e, spec.action_dim, w)
        self.action_decoder = CategoryMLP(e, w, c.hidden, spec.action_dim)
        self.pos = nn.Parameter(torch.randn(1, c.horizon, w) * 0.02)
        self.time_embed = nn.Sequential(nn.Linear(256, w), nn.SiLU(), nn.Linear(w, w), nn.SiLU())
        mlp = int(w * c.mlp_ratio)
        self.blocks = nn.ModuleList(
            [_DiTBlock(i % 2 == 0, w, c.heads, c.head_dim, mlp, spec.feature_dim) for i in range(c.depth)]
        )
        self.norm_out = nn.LayerNorm(w, elementwise_affine=False)
        self.ada_out = nn.Linear(w, 2 * w)
        nn.init.zeros_(self.ada_out.weight)
        nn.init.zeros_(self.ada_out.bias)
        self.proj_out = nn.Linear(w, w)

    # -- pieces computed once per prediction ----------------------------------------------------
    def context(self, features: Features) -> Tensor:
        """The feature sequence the DiT reads: a middle layer or the last, LayerNorm'd."""
        if self.config.feature_layer is None:
            x = features.tokens
        else:
            i = self.config.feature_layer
            if not -len(features.layers) <= i < len(features.layers):
                raise ContractError(
                    f"gr00t feature_layer={i}, but the backbone exposes {len(features.layers)} layers"
                )
            x = features.layers[i]
        return self.vlln(x.to(self.vlln.weight.dtype))

    def context_kv(self, features: Features) -> list[tuple[Tensor, Tensor] | None]:
        """Cross-attention K/V of every cross block (None for self-attention blocks)."""
        ctx = self.context(features)
        return [blk.kv(ctx) if blk.cross else None for blk in self.blocks]

    def accel_parts(self) -> dict[str, Any]:
        """The DiT's cross-attention K/V (once per chunk) and its denoising step (``num_steps`` times,
        same shapes each time)."""
        from plug_vla.core.accel_parts import AccelPart

        return {
            "context": AccelPart(self, "context_kv", static=True),
            "denoise_step": AccelPart(self, "velocity", static=True),
        }

    def embodiment(self, obs: Observation) -> Tensor:
        b = obs.batch_size
        if obs.embodiment_id is None:
            return torch.zeros(b, dtype=torch.long, device=obs.device)
        ids = obs.embodiment_id.to(obs.device).long().view(b)
        if bool(((ids < 0) | (ids >= self.config.num_embodiments)).any()):
            raise ContractError(
                f"embodiment ids {ids.tolist()} outside the head's {self.config.num_embodiments} slots"
            )
        return ids

    def state_token(self, obs: Observation, cat: Tensor) -> Tensor:
        return self.state_encoder(obs.state.unsqueeze(1), cat)

    # -- the network -----------------------------------------------------------------------------
    def velocity(
        self,
        x_t: Tensor,
        t: Tensor,
        state_tok: Tensor,
        ctx_kv: list[tuple[Tensor, Tensor] | None],
        ctx_mask: Tensor,
        cat: Tensor,
    ) -> Tensor:
        """Predicted velocity (B, H, D) at ``x_t`` and time ``t`` (B,), GR00T convention."""
        a = self.action_encoder(x_t, t, cat) + self.pos
        x = torch.cat([state_tok.to(a.dtype), a], dim=1)
        temb = self.time_embed(sinusoidal(t, 256).to(a.dtype))
        for i, blk in enumerate(self.blocks):
            x = blk(x, temb, ctx_kv[i], ctx_mask)
        shift, scale = self.ada_out(temb).unsqueeze(1).chunk(2, dim=-1)
        x = self.proj_out(self.norm_out(x) * (1 + scale) + shift)
        return self.action_decoder(x[:, 1:], cat)

    # -- training --------------------------------------------------------------------------------
    def loss(self, features: Features, obs: Observation, target: ActionTarget) -> HeadLoss:
        a = target.actions
        b = a.shape[0]
        c = self.config
        s = beta_sample((b,), c.time_alpha, c.time_beta, a.device)
        t = ((c.noise_s - s) / c.noise_s).clamp(0.0, 1.0)
        noise = torch.randn_like(a)
        tt = t.view(b, 1, 1).to(a.dtype)
        x_t = (1.0 - tt) * noise + tt * a
        cat = self.embodiment(obs)
        v = self.velocity(x_t, t, self.state_token(obs, cat), self.context_kv(features), features.mask, cat)
        loss = masked_mean(F.mse_loss(v.float(), (a - noise).float(), reduction="none"), target)
        return HeadLoss(loss, {"flow_mse": loss.detach()})

    # -- inference -------------------------------------------------------------------------------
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
        """Euler from t=0 (noise) to 1; prefixes inpaint the overlap as in the flow head."""
        b, h, d = features.batch_size, self.horizon, self.action_dim
        dev = features.tokens.device
        x = (noise if noise is not None else torch.randn(b, h, d, generator=generator, device=dev)).float()
        cat = self.embodiment(obs)
        kv = self.context_kv(features)
        state_tok = self.state_token(obs, cat)
        guide = prefix_actions is not None and prefix_weights is not None
        if guide:
            w = as_step_weights(prefix_weights.to(dev), b, h)  # type: ignore[union-attr]
            p = prefix_actions.to(dev).float()  # type: ignore[union-attr]
        n = self.config.num_steps
        for i in range(n):
            t = i / n
            v = self.velocity(x, torch.full((b,), t, device=dev), state_tok, kv, features.mask, cat).float()
            if guide:  # the velocity that would denoise straight to the prefix: (prefix - x) / (1 - t)
                v = v + w * ((p - x) / (1.0 - t) - v)
            x = x + v / n
        return ActionChunk(actions=x, normalized=True)
