"""pi0-style flow-matching action expert.

A separate transformer runs over ``[state token, H noisy action tokens]`` and attends to the
backbone prefix. Two knobs decide how:

- ``attend``: where the prefix keys/values come from. ``"tokens"`` projects ``Features.tokens``
  (any backbone); ``"layer_kv"`` projects the backbone's own per-layer K/V (``Features.layer_kv``),
  expert layer i reading backbone layer ``i * L_backbone // depth`` (SmolVLA / G0Tiny, where the
  counts match and layer i reads layer i).
- ``pattern``: ``"joint"`` layers attend to [prefix K/V, suffix K/V] at once (pi0's shared
  attention); ``"cross_self"`` alternates cross-attention to the prefix only (even layers) with
  self-attention over the suffix only (odd layers); ``"smolvla"`` is lerobot SmolVLA's expert
  exactly (0.6.1, ``attention_mode="cross_attn"``), see below; ``"g0tiny"`` is GalaxeaVLA G0Tiny's
  expert exactly (joint soft-capped attention with every backbone layer, the state through the
  expert, flow from t = 0 to 1): ``plug_vla/heads/flow_g0tiny.py`` has it and says how.

Either way the prefix K/V projections run once per ``sample`` (``prefix_kv``) and every denoising
step reuses them. Flow matching follows openpi: ``x_t = t * noise + (1 - t) * actions``, velocity
``noise - actions``, t=1 is pure noise, Euler from t=1 to 0 in ``num_steps`` steps.

``pattern: smolvla`` computes what lerobot's ``VLAFlowMatching`` computes, so a SmolVLA checkpoint
imported by ``plug_vla.importers.lerobot_smolvla`` predicts the same chunks. The expert is a stack of
Llama layers (RMSNorm, SwiGLU, no biases, RoPE, grouped-query attention with the backbone's K/V
heads). The state is not a suffix token: ``state_proj`` maps it to the backbone's width and the
backbone LM runs it as one more prefix token (``Features.lm.step``), which sees the whole prefix and
which the prefix does not see. Expert layer i reads backbone layer ``source_layer[i]``; where that
index is a multiple of ``self_attn_every`` the layer attends jointly to [the backbone's own K/V of
that layer, the action tokens' K/V] (causal over the actions, RoPE at absolute positions after the
prefix), otherwise it cross-attends to the backbone K/V passed through its own ``k``/``v``
projections (queries at positions 0..H-1, keys not rotated again). Time is embedded in float64 as
lerobot does.

Real-time chunking: ``prefix_actions``/``prefix_weights`` inpaint the start of the chunk. At each
step the velocity is blended toward the one that would denoise straight to the prefix
(``(x_t - prefix) / t``) with the given weight, so weight-1 steps land exactly on the prefix and the
free steps, which see the guided ones through attention, continue from them. This is training-free
and needs no backward pass (the RTC paper's guidance uses a vector-Jacobian product instead).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from plug_vla.core.contracts import ActionChunk, ActionTarget, ContractError, Features, HeadLoss, Observation
from plug_vla.heads.base import Head, HeadSpec, masked_mean
from plug_vla.heads.blocks import (
    MLP,
    Attention,
    KVProjection,
    RMSNorm,
    apply_preset,
    as_step_weights,
    beta_sample,
    sinusoidal,
)

PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {"horizon": 8, "width": 32, "depth": 2, "heads": 2, "head_dim": 16, "mlp_dim": 64},
    # README demo on a 2-core CPU (plug_vla/recipes/head/flow.yaml): about OFT's demo size
    "demo": {"width": 128, "depth": 4, "heads": 4, "head_dim": 32, "mlp_dim": 512},
    # GalaxeaVLA G0Tiny (configs/model/vla/g0tiny.yaml at 55d09c8): 720-wide 16-layer expert joined
    # with the 16 SmolVLM2 layers of the backbone's "g0tiny" prefix, 32-step chunks, 10 Euler steps
    "g0tiny": {
        "horizon": 32,
        "width": 720,
        "depth": 16,
        "heads": 15,
        "head_dim": 64,
        "mlp_dim": 2048,
        "attend": "layer_kv",
        "pattern": "g0tiny",
        "kv_heads": 5,
        "rope_base": 100_000.0,
        "norm_eps": 1e-5,
        "num_steps": 10,
        "decoder_layers": 2,
    },
    # LeRobot SmolVLA: same expert, 50-step chunks
    "smolvla": {
        "horizon": 50,
        "width": 720,
        "depth": 16,
        "heads": 15,
        "head_dim": 64,
        "mlp_dim": 2048,
        "attend": "layer_kv",
        "pattern": "smolvla",
        "kv_heads": 5,
    },
    # pi0: Gemma-300M-sized expert sharing attention with every VLM layer
    "pi0": {
        "horizon": 50,
        "width": 1024,
        "depth": 18,
        "heads": 8,
        "head_dim": 256,
        "mlp_dim": 4096,
        "attend": "layer_kv",
        "pattern": "joint",
    },
}


@dataclass
class FlowHeadConfig:
    preset: str | None = None
    horizon: int = 50
    width: int = 1024
    depth: int = 18
    heads: int = 8
    head_dim: int = 128
    mlp_dim: int = 4096
    attend: Literal["tokens", "layer_kv"] = "tokens"
    pattern: Literal["joint", "cross_self", "smolvla", "g0tiny"] = "joint"
    kv_heads: int | None = (
        None  # "smolvla"/"g0tiny": the backbone's K/V heads (None: backbone_kv_dim // head_dim)
    )
    self_attn_every: int = 2  # "smolvla": joint layers where source_layer % self_attn_every == 0
    norm_eps: float = 1e-5  # "smolvla": RMSNorm epsilon (the backbone LM's rms_norm_eps)
    rope_base: float = 10_000.0  # "smolvla": lerobot's apply_rope max_wavelength; "g0tiny": 100000
    decoder_layers: int = 2  # "g0tiny": the action decoder's Linear layers
    min_period: float = 4e-3  # sine-cosine time code periods
    max_period: float = 4.0
    num_steps: int = 10
    time_alpha: float = 1.5  # t ~ Beta(alpha, beta) mapped to [time_min, 1]
    time_beta: float = 1.0
    time_min: float = 0.001

    def __post_init__(self) -> None:
        apply_preset(self, PRESETS)


class LayerKVProjection(nn.Module):
    """Backbone layer K/V (B, h_b, N, d_b) -> expert K/V (B, heads, N, head_dim).

    SmolVLA's cross-attention layers apply the expert's k_proj/v_proj to the VLM's keys/values of
    the same layer; this is that pair of projections, as one module so it can be cached and counted.
    """

    def __init__(self, kv_dim: int, heads: int, head_dim: int, bias: bool = True) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.k = nn.Linear(kv_dim, heads * head_dim, bias=bias)
        self.v = nn.Linear(kv_dim, heads * head_dim, bias=bias)

    def forward(self, kv: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        def proj(x: Tensor, lin: nn.Linear) -> Tensor:
            b, h, n, d = x.shape
            y = lin(x.transpose(1, 2).reshape(b, n, h * d).to(lin.weight.dtype))
            return y.view(b, n, self.heads, self.head_dim).transpose(1, 2)

        return proj(kv[0], self.k), proj(kv[1], self.v)


def rope(x: Tensor, pos: Tensor, base: float) -> Tensor:
    """Rotary embedding of (B, heads, L, D) at (B, L) positions, in float32 as lerobot's apply_rope."""
    d = x.shape[-1] // 2
    inv = base ** ((2.0 / x.shape[-1]) * torch.arange(d, dtype=torch.float32, device=x.device))
    ang = pos.to(torch.float32)[:, None, :, None] / inv
    sin, cos = torch.sin(ang), torch.cos(ang)
    xf = x.float()
    x1, x2 = xf[..., :d], xf[..., d:]
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1).to(x.dtype)


def time_code(t: Tensor, dim: int, min_period: float, max_period: float) -> Tensor:
    """openpi / lerobot ``create_sinusoidal_pos_embedding``: float64 where the device has it."""
    dt = torch.float32 if t.device.type == "mps" else torch.float64
    frac = torch.linspace(0.0, 1.0, dim // 2, dtype=dt, device=t.device)
    period = min_period * (max_period / min_period) ** frac
    ang = (1.0 / period * 2 * math.pi)[None, :] * t.to(dt)[:, None]
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=1)


class SwiGLU(nn.Module):
    """Llama MLP: down(silu(gate(x)) * up(x)), no biases."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.gate = nn.Linear(dim, hidden, bias=False)
        self.up = nn.Linear(dim, hidden, bias=False)
        self.down = nn.Linear(hidden, dim, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.down(F.silu(self.gate(x)) * self.up(x))


@dataclass
class SmolVLAContext:
    """The prefix as every denoising step sees it (computed once per prediction).

    kv: per expert layer the keys/values its attention reads from the prefix, expanded to the query
    heads; mask: (B, N) bool over the prefix (state token included); next_pos: (B,) position of the
    first action token."""

    kv: list[tuple[Tensor, Tensor]]
    mask: Tensor
    next_pos: Tensor


class _SmolVLALayer(nn.Module):
    """One layer of lerobot SmolVLA's action expert (a Llama decoder layer): "joint" or "cross"."""

    def __init__(self, kind: str, cfg: FlowHeadConfig, kv_heads: int, backbone_kv_dim: int) -> None:
        super().__init__()
        w, h, hd = cfg.width, cfg.heads, cfg.head_dim
        self.kind, self.heads, self.kv_heads, self.head_dim = kind, h, kv_heads, hd
        self.rope_base = cfg.rope_base
        self.norm1, self.norm2 = RMSNorm(w, cfg.norm_eps), RMSNorm(w, cfg.norm_eps)
        self.q = nn.Linear(w, h * hd, bias=False)
        if kind == "joint":
            self.k = nn.Linear(w, kv_heads * hd, bias=False)
            self.v = nn.Linear(w, kv_heads * hd, bias=False)
            self.prefix_kv: nn.Module | None = None
        else:
            self.prefix_kv = LayerKVProjection(backbone_kv_dim, kv_heads, hd, bias=False)
        self.o = nn.Linear(h * hd, w, bias=False)
        self.mlp = SwiGLU(w, cfg.mlp_dim)

    def expand(self, x: Tensor) -> Tensor:
        """(B, kv_heads, N, D) -> (B, heads, N, D): query head j reads K/V head j // groups."""
        return x.repeat_interleave(self.heads // self.kv_heads, dim=1)

    def context_kv(self, kv: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        """The prefix K/V this layer attends to, from the backbone's (B, kv_heads, N, D) layer K/V."""
        if self.prefix_kv is not None:
            kv = self.prefix_kv(kv)
        dt = self.q.weight.dtype
        return self.expand(kv[0].to(dt)), self.expand(kv[1].to(dt))

    def forward(
        self, x: Tensor, kv: tuple[Tensor, Tensor], mask: Tensor, pos: Tensor, causal: Tensor
    ) -> Tensor:
        """x (B, H, w); kv from ``context_kv``; mask (B, N) prefix validity; pos (B, H) absolute
        positions of the action tokens; causal (H, H) bool."""
        b, n = x.shape[:2]
        h = self.norm1(x)
        q = self.q(h).view(b, n, self.heads, self.head_dim).transpose(1, 2)
        m = mask[:, None, None, :].expand(b, 1, n, -1)
        if self.kind == "joint":
            q = rope(q, pos, self.rope_base)
            ks = self.k(h).view(b, n, self.kv_heads, self.head_dim).transpose(1, 2)
            vs = self.v(h).view(b, n, self.kv_heads, self.head_dim).transpose(1, 2)
            ks = rope(ks, pos, self.rope_base)
            k, v = torch.cat([kv[0], self.expand(ks)], 2), torch.cat([kv[1], self.expand(vs)], 2)
            m = torch.cat([m, causal[None, None].expand(b, 1, n, n)], dim=-1)
        else:
            q = rope(q, pos - pos[:, :1], self.rope_base)
            k, v = kv
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=m)
        x = x + self.o(o.transpose(1, 2).reshape(b, n, self.heads * self.head_dim))
        return x + self.mlp(self.norm2(x))


class _ExpertLayer(nn.Module):
    """One expert layer: "joint" (prefix + suffix keys), "cross" (prefix only) or "self" (suffix only)."""

    def __init__(self, kind: str, cfg: FlowHeadConfig, spec: HeadSpec) -> None:
        super().__init__()
        w, h, hd = cfg.width, cfg.heads, cfg.head_dim
        self.kind = kind
        self.norm1, self.norm2 = nn.LayerNorm(w), nn.LayerNorm(w)
        self.attn = Attention(w, h, hd)
        self.self_kv = KVProjection(w, h, hd) if kind != "cross" else None
        self.prefix_kv: nn.Module | None = None
        if kind != "self":
            if cfg.attend == "tokens":
                self.prefix_kv = KVProjection(spec.feature_dim, h, hd, norm=True)
            else:
                self.prefix_kv = LayerKVProjection(spec.backbone_kv_dim, h, hd)
        self.mlp = MLP(w, cfg.mlp_dim)

    def forward(
        self,
        x: Tensor,
        prefix: tuple[Tensor, Tensor] | None,
        prefix_mask: Tensor,
        suffix_mask: Tensor,
    ) -> Tensor:
        h = self.norm1(x)
        b, s = x.shape[:2]
        if self.kind == "self":
            assert self.self_kv is not None
            k, v = self.self_kv(h)
            mask = suffix_mask[None, None]
        elif self.kind == "cross":
            assert prefix is not None
            k, v = prefix
            mask = prefix_mask[:, None, None, :]
        else:
            assert prefix is not None and self.self_kv is not None
            ks, vs = self.self_kv(h)
            k, v = torch.cat([prefix[0], ks], dim=2), torch.cat([prefix[1], vs], dim=2)
            pm = prefix_mask[:, None, None, :].expand(b, 1, s, -1)
            mask = torch.cat([pm, suffix_mask[None, None].expand(b, 1, s, s)], dim=-1)
        x = x + self.attn(h, k, v, mask)
        return x + self.mlp(self.norm2(x))


class FlowHead(Head):
    """Flow-matching action expert over [state, noisy actions], attending to the backbone prefix."""

    Config = FlowHeadConfig

    def __init__(self, config: FlowHeadConfig, spec: HeadSpec, assets: Path | None = None) -> None:
        super().__init__(config, spec, assets)
        c = config
        self.wants_layer_kv = c.attend == "layer_kv"  # type: ignore[misc]  # per instance: depends on config
        if self.wants_layer_kv and (spec.backbone_layers <= 0 or spec.backbone_kv_dim <= 0):
            raise ContractError(
                "flow head with attend='layer_kv' needs a backbone exposing per-layer K/V "
                f"(HeadSpec.backbone_layers={spec.backbone_layers}, backbone_kv_dim={spec.backbone_kv_dim}); "
                "use attend='tokens' for this backbone"
            )
        nb = max(spec.backbone_layers, 1)
        self.source_layer = [i * nb // c.depth for i in range(c.depth)]
        self.smolvla = c.pattern == "smolvla"
        self.g0tiny = c.pattern == "g0tiny"
        if self.smolvla:
            self._init_smolvla(c, spec)
            return
        if self.g0tiny:
            self._init_g0tiny(c, spec)
            return
        if c.pattern == "joint":
            kinds = ["joint"] * c.depth
        else:
            kinds = ["cross" if i % 2 == 0 else "self" for i in range(c.depth)]
        self.layers = nn.ModuleList([_ExpertLayer(k, c, spec) for k in kinds])
        w = c.width
        self.state_proj = nn.Linear(spec.state_dim, w)
        self.action_in = nn.Linear(spec.action_dim, w)
        self.time_mlp = nn.Sequential(nn.Linear(2 * w, w), nn.SiLU(), nn.Linear(w, w))
        self.pos = nn.Parameter(torch.randn(1, c.horizon + 1, w) * 0.02)
        self.norm = nn.LayerNorm(w)
        self.action_out = nn.Linear(w, spec.action_dim)
        # suffix attention: the state token sees itself only; action tokens see the whole suffix
        sm = torch.ones(c.horizon + 1, c.horizon + 1, dtype=torch.bool)
        sm[0, 1:] = False
        self.register_buffer("suffix_mask", sm, persistent=False)

    def _init_smolvla(self, c: FlowHeadConfig, spec: HeadSpec) -> None:
        if not self.wants_layer_kv:
            raise ContractError(
                "flow pattern 'smolvla' reads the backbone's layer K/V: set attend='layer_kv'"
            )
        if not spec.backbone_has_lm:
            raise ContractError(
                "flow pattern 'smolvla' runs the state token through the backbone's language model; "
                "this backbone has none"
            )
        kvh = c.kv_heads or spec.backbone_kv_dim // c.head_dim
        if kvh * c.head_dim != spec.backbone_kv_dim or c.heads % kvh:
            raise ContractError(
                f"flow pattern 'smolvla': kv_heads {kvh} x head_dim {c.head_dim} must equal the backbone's "
                f"K/V width {spec.backbone_kv_dim} and divide heads {c.heads}"
            )
        every = c.self_attn_every
        kinds = ["joint" if every > 0 and s % every == 0 else "cross" for s in self.source_layer]
        self.layers = nn.ModuleList([_SmolVLALayer(k, c, kvh, spec.backbone_kv_dim) for k in kinds])
        w = c.width
        self.state_proj = nn.Linear(spec.state_dim, spec.feature_dim)
        self.action_in = nn.Linear(spec.action_dim, w)
        self.time_mlp = nn.Sequential(nn.Linear(2 * w, w), nn.SiLU(), nn.Linear(w, w))
        self.norm = RMSNorm(w, c.norm_eps)
        self.action_out = nn.Linear(w, spec.action_dim)
        self.register_buffer(
            "causal", torch.ones(c.horizon, c.horizon, dtype=torch.bool).tril(), persistent=False
        )

    def _init_g0tiny(self, c: FlowHeadConfig, spec: HeadSpec) -> None:
        from plug_vla.heads.flow_g0tiny import G0TinyExpert

        if not self.wants_layer_kv:
            raise ContractError("flow pattern 'g0tiny' joins the backbone's layer K/V: set attend='layer_kv'")
        kvh = c.kv_heads or spec.backbone_kv_dim // c.head_dim
        if kvh * c.head_dim != spec.backbone_kv_dim or c.heads % kvh:
            raise ContractError(
                f"flow pattern 'g0tiny': kv_heads {kvh} x head_dim {c.head_dim} must equal the backbone's "
                f"K/V width {spec.backbone_kv_dim} and divide heads {c.heads}"
            )
        if spec.backbone_layers != c.depth:
            raise ContractError(
                f"flow pattern 'g0tiny' joins expert layer i with backbone layer i: depth {c.depth} must equal "
                f"the backbone's {spec.backbone_layers} layers (set backbone.layers or head.depth)"
            )
        if c.decoder_layers < 1:
            raise ContractError(f"flow: decoder_layers must be >= 1, got {c.decoder_layers}")
        c.kv_heads = kvh
        self.expert = G0TinyExpert(c, spec.action_dim, spec.state_dim)

    def g0tiny_context(self, features: Features, state: Tensor) -> Any:
        if len(features.layer_kv) != self.spec.backbone_layers:
            raise ContractError(
                f"flow head expects K/V of {self.spec.backbone_layers} backbone layers, "
                f"Features.layer_kv has {len(features.layer_kv)} (encode with want_layer_kv=True)"
            )
        return self.expert.context(features.layer_kv, features.mask, state)

    def accel_parts(self) -> dict[str, Any]:
        """The denoising step (run ``num_steps`` times per chunk, same shapes each time) and, for
        the generic patterns, the prefix K/V projections run once per chunk."""
        from plug_vla.core.accel_parts import AccelPart

        if self.g0tiny:
            return {"denoise_step": AccelPart(self.expert, "velocity", static=True)}
        if self.smolvla:  # the state token runs through the backbone's LM (its own part)
            return {"denoise_step": AccelPart(self, "smolvla_velocity", static=True)}
        return {
            "prefix_kv": AccelPart(self, "prefix_kv", static=True),
            "denoise_step": AccelPart(self, "velocity", static=True),
        }

    # -- pattern "smolvla" -------------------------------------------------------------------------
    def smolvla_context(self, features: Features, state: Tensor) -> SmolVLAContext:
        """Append the state token to the prefix through the backbone LM, then project every expert
        layer's prefix K/V once (reused by each denoising step)."""
        if features.lm is None or features.cache is None:
            raise ContractError(
                "flow pattern 'smolvla' needs the backbone's LM handle and prefix cache "
                "(encode with want_layer_kv=True)"
            )
        s = self.state_proj(state.to(self.state_proj.weight.dtype))
        _, cache = features.lm.step(s[:, None], features.cache)
        if len(cache.kv) != self.spec.backbone_layers:
            raise ContractError(
                f"flow head expects K/V of {self.spec.backbone_layers} backbone layers, got {len(cache.kv)}"
            )
        kv = [
            layer.context_kv(cache.kv[src]) for layer, src in zip(self.layers, self.source_layer, strict=True)
        ]
        return SmolVLAContext(kv=kv, mask=cache.mask, next_pos=cache.next_pos)

    def smolvla_velocity(self, x_t: Tensor, t: Tensor, ctx: SmolVLAContext) -> Tensor:
        """lerobot's ``denoise_step``: velocity (B, H, D) at noisy actions ``x_t``, time ``t`` (B,)."""
        c = self.config
        dt = self.action_in.weight.dtype
        a = self.action_in(x_t.to(dt))
        te = time_code(t, a.shape[-1], c.min_period, c.max_period).to(dt)
        x = self.time_mlp(torch.cat([a, te[:, None].expand_as(a)], dim=-1))
        h = x.shape[1]
        pos = ctx.next_pos[:, None] + torch.arange(h, device=x.device)[None, :]
        causal = self.causal[:h, :h]
        for layer, kv in zip(self.layers, ctx.kv, strict=True):
            x = layer(x, kv, ctx.mask, pos, causal)
        return self.action_out(self.norm(x)).float()

    # -- the network -----------------------------------------------------------------------------
    def prefix_kv(self, features: Features) -> list[tuple[Tensor, Tensor] | None]:
        """Every layer's prefix keys/values; computed once per prediction, reused by each step."""
        if self.wants_layer_kv and len(features.layer_kv) != self.spec.backbone_layers:
            raise ContractError(
                f"flow head expects K/V of {self.spec.backbone_layers} backbone layers, "
                f"Features.layer_kv has {len(features.layer_kv)} (encode with want_layer_kv=True)"
            )
        out: list[tuple[Tensor, Tensor] | None] = []
        for i, layer in enumerate(self.layers):
            if layer.prefix_kv is None:
                out.append(None)
            elif self.wants_layer_kv:
                out.append(layer.prefix_kv(features.layer_kv[self.source_layer[i]]))
            else:
                out.append(layer.prefix_kv(features.tokens))
        return out

    def velocity(
        self,
        x_t: Tensor,
        t: Tensor,
        state: Tensor,
        prefix_kv: list[tuple[Tensor, Tensor] | None],
        prefix_mask: Tensor,
    ) -> Tensor:
        """Predicted velocity (B, H, D) at noisy actions ``x_t`` and time ``t`` (B,)."""
        dt = self.action_in.weight.dtype
        a = self.action_in(x_t.to(dt))
        te = sinusoidal(t, a.shape[-1]).to(dt).unsqueeze(1).expand_as(a)
        a = self.time_mlp(torch.cat([a, te], dim=-1))
        x = torch.cat([self.state_proj(state.to(dt)).unsqueeze(1), a], dim=1) + self.pos
        for i, layer in enumerate(self.layers):
            x = layer(x, prefix_kv[i], prefix_mask, self.suffix_mask)
        return self.action_out(self.norm(x[:, 1:]))

    # -- training --------------------------------------------------------------------------------
    def loss(self, features: Features, obs: Observation, target: ActionTarget) -> HeadLoss:
        a = target.actions
        b = a.shape[0]
        if self.g0tiny:
            v, u = self.expert.flow_loss_terms(a, self.g0tiny_context(features, obs.state))
            loss = masked_mean(F.mse_loss(v.float(), u.float(), reduction="none"), target)
            return HeadLoss(loss, {"flow_mse": loss.detach()})
        noise = torch.randn_like(a)
        c = self.config
        t = beta_sample((b,), c.time_alpha, c.time_beta, a.device) * (1.0 - c.time_min) + c.time_min
        tt = t.view(b, 1, 1).to(a.dtype)
        x_t = tt * noise + (1.0 - tt) * a
        u = noise - a
        if self.smolvla:
            v = self.smolvla_velocity(x_t, t, self.smolvla_context(features, obs.state))
        else:
            v = self.velocity(x_t, t, obs.state, self.prefix_kv(features), features.mask)
        loss = masked_mean(F.mse_loss(v.float(), u.float(), reduction="none"), target)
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
        b, h, d = features.batch_size, self.horizon, self.action_dim
        dev = features.tokens.device
        x = noise if noise is not None else torch.randn(b, h, d, generator=generator, device=dev)
        x = x.float()
        if self.g0tiny:
            ctx0 = self.g0tiny_context(features, obs.state)
            if prefix_actions is not None and prefix_weights is not None:
                w0 = as_step_weights(prefix_weights.to(dev), b, h)
                out = self.expert.flow_sample(x, ctx0, prefix_actions.to(dev).float(), w0)
            else:
                out = self.expert.flow_sample(x, ctx0)
            return ActionChunk(actions=out, normalized=True)
        if self.smolvla:
            ctx = self.smolvla_context(features, obs.state)
        else:
            kv = self.prefix_kv(features)
        guide = prefix_actions is not None and prefix_weights is not None
        if guide:
            w = as_step_weights(prefix_weights.to(dev), b, h)  # type: ignore[union-attr]
            p = prefix_actions.to(dev).float()  # type: ignore[union-attr]
        n = self.config.num_steps
        for i in range(n):
            t = 1.0 - i / n
            tb = torch.full((b,), t, device=dev)
            if self.smolvla:
                v = self.smolvla_velocity(x, tb, ctx)
            else:
                v = self.velocity(x, tb, obs.state, kv, features.mask).float()
            if guide:
                v = v + w * ((x - p) / t - v)
            x = x - v / n
        return ActionChunk(actions=x, normalized=True)
