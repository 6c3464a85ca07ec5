"""Flow and GR00T heads against a hand-written reference forward over the same weights.

The cached-vs-uncached tests in test_head_flow.py / test_head_gr00t.py call the head's own
``velocity()`` and ``prefix_kv()`` / ``context_kv()``, so a bug inside those (prefix K/V zeroed,
the mask dropped, the wrong backbone layer read) passes them. Here every step is recomputed from
the state dict in float64 with explicit matmuls and a masked softmax, nothing of the head's code
called: a wrong prefix K/V, mask, layer choice, AdaLN or Euler direction fails.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

from plug_vla.heads.flow import FlowHead
from plug_vla.heads.gr00t import Gr00tHead
from tests.heads.kit import SPEC, build_head, gen, make_features, make_obs

B = 2
P = dict[str, Tensor]


# -- the reference, from the formulas ---------------------------------------------------------------
def lin(x: Tensor, p: P, name: str) -> Tensor:
    y = x @ p[f"{name}.weight"].T
    return y + p[f"{name}.bias"] if f"{name}.bias" in p else y


def layer_norm(x: Tensor, p: P | None = None, name: str = "", eps: float = 1e-5) -> Tensor:
    mu = x.mean(-1, keepdim=True)
    y = (x - mu) / torch.sqrt(((x - mu) ** 2).mean(-1, keepdim=True) + eps)
    return y * p[f"{name}.weight"] + p[f"{name}.bias"] if p is not None else y


def gelu_tanh(x: Tensor) -> Tensor:
    return 0.5 * x * (1 + torch.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x**3)))


def silu(x: Tensor) -> Tensor:
    return x / (1 + torch.exp(-x))


def sincos(t: Tensor, dim: int) -> Tensor:
    """sin/cos of t at periods 4e-3 .. 4 spaced geometrically over dim/2 frequencies, in float32 as
    the heads' time code is (angles reach 2 pi / 4e-3, where float32 rounding is ~1e-4: more than
    the tolerance below, so the reference rounds the same way instead of being more exact)."""
    frac = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float32)
    period = 4e-3 * (4.0 / 4e-3) ** frac
    ang = t.float()[:, None] * (2.0 * math.pi / period)[None]
    return torch.cat([torch.sin(ang), torch.cos(ang)], -1).double()


def split_heads(x: Tensor, heads: int) -> Tensor:
    b, n, c = x.shape
    return x.view(b, n, heads, c // heads).permute(0, 2, 1, 3)


def merge_heads(x: Tensor) -> Tensor:
    b, h, n, d = x.shape
    return x.permute(0, 2, 1, 3).reshape(b, n, h * d)


def attend(q: Tensor, k: Tensor, v: Tensor, allowed: Tensor) -> Tensor:
    """softmax(q k^T / sqrt(d) over allowed keys) v; allowed (B, Lq, Lk) bool."""
    s = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
    s = s.masked_fill(~allowed[:, None], float("-inf"))
    return torch.softmax(s, -1) @ v


def kv_of(x: Tensor, p: P, name: str, heads: int) -> tuple[Tensor, Tensor]:
    """A fused K/V projection whose output is laid out (N, 2, heads, head_dim)."""
    y = lin(x, p, name)
    b, n, c = y.shape
    y = y.view(b, n, 2, heads, c // (2 * heads))
    return y[:, :, 0].permute(0, 2, 1, 3), y[:, :, 1].permute(0, 2, 1, 3)


def mlp(x: Tensor, p: P, name: str) -> Tensor:
    return lin(gelu_tanh(lin(x, p, f"{name}.fc1")), p, f"{name}.fc2")


def params(head: torch.nn.Module) -> P:
    return {k: v.detach().double() for k, v in head.state_dict().items()}


def randomize(head: torch.nn.Module, seed: int) -> None:
    """Random values for every weight, the zero-initialized AdaLN ones included, so each counts."""
    g = gen(seed)
    with torch.no_grad():
        for name, p in head.named_parameters():
            scale = 0.3 if p.ndim > 1 else 0.1
            base = 1.0 if ("norm" in name or "vlln" in name) and name.endswith("weight") else 0.0
            p.copy_(base + torch.randn(p.shape, generator=g) * scale)


# -- flow -------------------------------------------------------------------------------------------
def flow_velocity_ref(p: P, head: FlowHead, x_t: Tensor, t: float, state: Tensor, feats) -> Tensor:  # type: ignore[no-untyped-def]
    c, b = head.config, x_t.shape[0]
    h = c.heads
    a = lin(x_t.double(), p, "action_in")
    te = sincos(torch.full((b,), t), c.width)[:, None].expand_as(a)
    a = lin(silu(lin(torch.cat([a, te], -1), p, "time_mlp.0")), p, "time_mlp.2")
    x = torch.cat([lin(state.double(), p, "state_proj")[:, None], a], 1) + p["pos"]
    s, n = x.shape[1], feats.tokens.shape[1]
    pmask = feats.mask[:, None, :].expand(b, s, n)
    smask = torch.ones(s, s, dtype=torch.bool)
    smask[0, 1:] = False  # the state token sees itself; action tokens see every suffix token
    smask = smask[None].expand(b, s, s)
    kinds = ["joint"] * c.depth if c.pattern == "joint" else ["cross", "self"] * c.depth
    for i, kind in enumerate(kinds[: c.depth]):
        pre = f"layers.{i}"
        hh = layer_norm(x, p, f"{pre}.norm1")
        q = split_heads(lin(hh, p, f"{pre}.attn.q"), h)
        keys, vals, allowed = [], [], []
        if kind != "self":
            if c.attend == "tokens":
                ctx = layer_norm(feats.tokens.double(), p, f"{pre}.prefix_kv.norm")
                kp, vp = kv_of(ctx, p, f"{pre}.prefix_kv.proj", h)
            else:
                src = i * SPEC.backbone_layers // c.depth
                kb, vb = (merge_heads(z.double()) for z in feats.layer_kv[src])
                kp = split_heads(lin(kb, p, f"{pre}.prefix_kv.k"), h)
                vp = split_heads(lin(vb, p, f"{pre}.prefix_kv.v"), h)
            keys.append(kp), vals.append(vp), allowed.append(pmask)
        if kind != "cross":
            ks, vs = kv_of(hh, p, f"{pre}.self_kv.proj", h)
            keys.append(ks), vals.append(vs), allowed.append(smask)
        o = attend(q, torch.cat(keys, 2), torch.cat(vals, 2), torch.cat(allowed, -1))
        x = x + lin(merge_heads(o), p, f"{pre}.attn.out")
        x = x + mlp(layer_norm(x, p, f"{pre}.norm2"), p, f"{pre}.mlp")
    return lin(layer_norm(x, p, "norm")[:, 1:], p, "action_out")


def flow_sample_ref(head: FlowHead, feats, obs, noise: Tensor) -> Tensor:  # type: ignore[no-untyped-def]
    """openpi's Euler loop: t from 1 (noise) to 0, x <- x - v / n."""
    p, x, n = params(head), noise.double(), head.config.num_steps
    for i in range(n):
        x = x - flow_velocity_ref(p, head, x, 1.0 - i / n, obs.state, feats) / n
    return x


@pytest.mark.parametrize(
    ("attend_", "pattern"),
    [("tokens", "joint"), ("tokens", "cross_self"), ("layer_kv", "joint"), ("layer_kv", "cross_self")],
)
def test_flow_sample_matches_reference_attention(attend_: str, pattern: str) -> None:
    head = build_head("flow", attend=attend_, pattern=pattern, num_steps=3)
    assert isinstance(head, FlowHead)
    randomize(head, 7)
    head.double().eval()  # float64 weights: the comparison is limited by sample()'s float32 state only
    feats, obs = make_features(B), make_obs(B)
    noise = torch.randn(B, head.horizon, SPEC.action_dim, generator=gen(0))
    got = head.sample(feats, obs, noise=noise).actions.double()
    ref = flow_sample_ref(head, feats, obs, noise)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
    # the check can see the prefix: other features move the reference far beyond the tolerance
    assert (flow_sample_ref(head, make_features(B, seed=9), obs, noise) - ref).abs().max() > 1e-3


# -- gr00t ------------------------------------------------------------------------------------------
def cat_lin(x: Tensor, p: P, name: str, cat: Tensor) -> Tensor:
    """Per-sample weight bank: x (B, L, in) @ W[cat] (B, in, out) + b[cat]."""
    return x @ p[f"{name}.weight"][cat] + p[f"{name}.bias"][cat][:, None]


def cat_mlp(x: Tensor, p: P, name: str, cat: Tensor) -> Tensor:
    return cat_lin(torch.relu(cat_lin(x, p, f"{name}.fc1", cat)), p, f"{name}.fc2", cat)


def gr00t_velocity_ref(p: P, head: Gr00tHead, x_t: Tensor, t: float, obs, feats) -> Tensor:  # type: ignore[no-untyped-def]
    c, b = head.config, x_t.shape[0]
    h, w = c.heads, c.heads * c.head_dim
    cat = obs.embodiment_id.long()
    tt = torch.full((b,), t)
    state = cat_mlp(obs.state.double()[:, None], p, "state_encoder", cat)
    a1 = cat_lin(x_t.double(), p, "action_encoder.w1", cat)
    a = cat_lin(torch.cat([a1, sincos(tt, w)[:, None].expand_as(a1)], -1), p, "action_encoder.w2", cat)
    a = cat_lin(silu(a), p, "action_encoder.w3", cat) + p["pos"]
    x = torch.cat([state, a], 1)
    temb = silu(lin(silu(lin(sincos(tt, 256), p, "time_embed.0")), p, "time_embed.2"))
    ctx = layer_norm(feats.tokens.double(), p, "vlln")
    s, n = x.shape[1], ctx.shape[1]
    for i in range(c.depth):
        pre = f"blocks.{i}"
        sh1, sc1, g1, sh2, sc2, g2 = lin(temb, p, f"{pre}.ada")[:, None].chunk(6, -1)
        hh = layer_norm(x) * (1 + sc1) + sh1
        q = split_heads(lin(hh, p, f"{pre}.attn.q"), h)
        if i % 2 == 0:  # cross-attention to the LayerNorm'd features, padding masked
            k, v = kv_of(ctx, p, f"{pre}.kv.proj", h)
            allowed = feats.mask[:, None, :].expand(b, s, n)
        else:
            k, v = kv_of(hh, p, f"{pre}.kv.proj", h)
            allowed = torch.ones(b, s, s, dtype=torch.bool)
        x = x + (1 + g1) * lin(merge_heads(attend(q, k, v, allowed)), p, f"{pre}.attn.out")
        x = x + (1 + g2) * mlp(layer_norm(x) * (1 + sc2) + sh2, p, f"{pre}.mlp")
    shift, scale = lin(temb, p, "ada_out")[:, None].chunk(2, -1)
    x = lin(layer_norm(x) * (1 + scale) + shift, p, "proj_out")
    return cat_mlp(x[:, 1:], p, "action_decoder", cat)


def test_gr00t_sample_matches_reference_attention() -> None:
    head = build_head("gr00t", num_steps=3)
    assert isinstance(head, Gr00tHead)
    randomize(head, 8)
    head.double().eval()
    feats, obs = make_features(B), make_obs(B)
    noise = torch.randn(B, head.horizon, SPEC.action_dim, generator=gen(0))
    got = head.sample(feats, obs, noise=noise).actions.double()
    p, x, n = params(head), noise.double(), head.config.num_steps
    for i in range(n):  # GR00T's Euler loop: t from 0 (noise) to 1, x <- x + v / n
        x = x + gr00t_velocity_ref(p, head, x, i / n, obs, feats) / n
    torch.testing.assert_close(got, x, rtol=1e-5, atol=1e-5)
    assert (got - head.sample(make_features(B, seed=9), obs, noise=noise).actions).abs().max() > 1e-3
