"""SmolVLA-class policies as static-shape functional code: one chunk in a few milliseconds.

For a policy built from the ``smolvlm`` backbone with ``prefix: smolvla`` and the ``flow`` head with
``pattern: smolvla`` (G0Tiny, lerobot SmolVLA imports). It computes the same function as
``VLAPolicy.predict_action`` and the head's loss (tests hold it to 1e-5 in float32 on the CPU),
arranged for speed:

- one pass of the language model over [camera tokens, instruction padded to a fixed length, padding
  to a multiple of 8, state token] with a mask (the prefix does not see the state, the state sees
  the prefix), keeping each layer's K/V; the last layer computes only its K/V (nothing reads its
  output);
- fused weights (q|k|v, gate|up, the expert's q|k|v), SDPA everywhere, the expert's prefix K/V (and
  their projections in cross layers) computed once per chunk;
- each denoising step's time embedding and its share of the first time-MLP layer precomputed;
- uint8 images, state normalization and action unnormalization on the device;
- optionally ``torch.compile`` of each layer function (weights are arguments, so one compiled graph
  serves every layer of a kind) and the chunk as two CUDA graphs, vision and the rest, so that the
  instruction, state and noise are staged while vision runs (static buffers in and out).

Training (``loss``) uses the same layer functions with autograd: with the VLM frozen, the vision
tower and the prefix run without gradients and only the state token goes through the frozen LLM
with them (what ``train_state_proj`` needs); ``full=True`` trains everything.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.nn.attention import SDPBackend, sdpa_kernel

from plug_vla.accel import kernels as K
from plug_vla.accel.kernels import apply_rope, rms
from plug_vla.backbones.hf_vlm import resize_images
from plug_vla.core.contracts import ContractError
from plug_vla.heads.flow import time_code

# ---------------------------------------------------------------------------------------------
# Functional blocks (weights are arguments: one compiled graph per kind of layer)
# ---------------------------------------------------------------------------------------------


def rope_tables(pos: Tensor, dim: int, base: float) -> tuple[Tensor, Tensor]:
    """(B, L) positions -> cos, sin of shape (B, 1, L, dim / 2), float32 (lerobot's apply_rope)."""
    inv = base ** ((2.0 / dim) * torch.arange(dim // 2, dtype=torch.float32, device=pos.device))
    ang = pos.to(torch.float32)[:, None, :, None] / inv
    return torch.cos(ang), torch.sin(ang)


SDPA_BACKENDS = {
    "math": SDPBackend.MATH,
    "flash": SDPBackend.FLASH_ATTENTION,
    "efficient": SDPBackend.EFFICIENT_ATTENTION,
    "cudnn": SDPBackend.CUDNN_ATTENTION,
}


def attend(q: Tensor, k: Tensor, v: Tensor, mask: Tensor, backends: tuple[str, ...] = ()) -> Tensor:
    """SDPA, restricted to ``backends`` (names of ``SDPA_BACKENDS``) when given: at 32 query rows the
    default (cuDNN on Hopper) costs more around the kernel than in it (bench/NOTES.md)."""
    if not backends:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    with sdpa_kernel([SDPA_BACKENDS[b] for b in backends]):
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)


def expand(x: Tensor, groups: int) -> Tensor:
    """Grouped-query K/V (B, kv_heads, N, D) -> (B, heads, N, D)."""
    return x if groups == 1 else x.repeat_interleave(groups, dim=1)


def vision_layer(
    x: Tensor, ln1w: Tensor, ln1b: Tensor, qkvw: Tensor, qkvb: Tensor, ow: Tensor, ob: Tensor,
    ln2w: Tensor, ln2b: Tensor, f1w: Tensor, f1b: Tensor, f2w: Tensor, f2b: Tensor, *, heads: int, eps: float,
) -> Tensor:  # fmt: skip
    """SigLIP / Idefics3 encoder layer."""
    b, n, c = x.shape
    h = F.layer_norm(x, (c,), ln1w, ln1b, eps)
    qkv = F.linear(h, qkvw, qkvb).view(b, n, 3, heads, c // heads).permute(2, 0, 3, 1, 4)
    o = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
    x = x + F.linear(o.transpose(1, 2).reshape(b, n, c), ow, ob)
    h = F.layer_norm(x, (c,), ln2w, ln2b, eps)
    return x + F.linear(F.gelu(F.linear(h, f1w, f1b), approximate="tanh"), f2w, f2b)


def llm_layer(
    x: Tensor, cos: Tensor, sin: Tensor, mask: Tensor, inw: Tensor, qkvw: Tensor, ow: Tensor, postw: Tensor,
    guw: Tensor, dw: Tensor, *, heads: int, kvh: int, hd: int, eps: float, kernels: bool = False,
) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """Llama decoder layer over the whole prefix; returns (x, K after RoPE, V) of this layer.
    ``kernels``: its products through plug_vla.accel.kernels' skinny GEMM, norms, SwiGLU and
    residuals inside (the attention stays SDPA's)."""
    b, n, _ = x.shape
    if kernels:
        qkv = K.skinny_linear(x, qkvw, norm=inw, eps=eps)
    else:
        qkv = F.linear(rms(x, inw, eps), qkvw)
    q, k, v = qkv.split([heads * hd, kvh * hd, kvh * hd], -1)
    q = apply_rope(q.view(b, n, heads, hd).transpose(1, 2), cos, sin)
    k = apply_rope(k.view(b, n, kvh, hd).transpose(1, 2), cos, sin)
    v = v.view(b, n, kvh, hd).transpose(1, 2)
    g = heads // kvh
    o = F.scaled_dot_product_attention(q, expand(k, g), expand(v, g), attn_mask=mask)
    o = o.transpose(1, 2).reshape(b, n, heads * hd)
    if kernels:
        x = K.skinny_linear(o, ow, res=x)
        return _mlp_block(x, postw, guw, dw, eps, K.skinny_linear), k, v
    x = x + F.linear(o, ow)
    gate, up = F.linear(rms(x, postw, eps), guw).chunk(2, -1)
    return x + F.linear(F.silu(gate) * up, dw), k, v


def llm_kv(
    x: Tensor, cos: Tensor, sin: Tensor, inw: Tensor, kvw: Tensor, *, kvh: int, hd: int, eps: float,
    kernels: bool = False,
) -> tuple[Tensor, Tensor]:  # fmt: skip
    """The last LLM layer: only its K/V are read (by the expert)."""
    b, n, _ = x.shape
    kv = K.skinny_linear(x, kvw, norm=inw, eps=eps) if kernels else F.linear(rms(x, inw, eps), kvw)
    k, v = kv.view(b, n, 2, kvh, hd).permute(2, 0, 3, 1, 4)
    return apply_rope(k, cos, sin), v


def llm_state_layer(
    s: Tensor, cos: Tensor, sin: Tensor, kp: Tensor, vp: Tensor, mask: Tensor, inw: Tensor, qkvw: Tensor,
    ow: Tensor, postw: Tensor, guw: Tensor, dw: Tensor, *, heads: int, kvh: int, hd: int, eps: float,
) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """The state token (B, 1, C) through one LLM layer over the prefix K/V (``kp``/``vp`` without the
    state slot). Returns (s, its K, its V)."""
    b = s.shape[0]
    h = rms(s, inw, eps)
    q, k, v = F.linear(h, qkvw).split([heads * hd, kvh * hd, kvh * hd], -1)
    q = apply_rope(q.view(b, 1, heads, hd).transpose(1, 2), cos, sin)
    k = apply_rope(k.view(b, 1, kvh, hd).transpose(1, 2), cos, sin)
    v = v.view(b, 1, kvh, hd).transpose(1, 2)
    g = heads // kvh
    kk, vv = torch.cat([kp, k], 2), torch.cat([vp, v], 2)
    o = F.scaled_dot_product_attention(q, expand(kk, g), expand(vv, g), attn_mask=mask)
    s = s + F.linear(o.transpose(1, 2).reshape(b, 1, heads * hd), ow)
    gate, up = F.linear(rms(s, postw, eps), guw).chunk(2, -1)
    return s + F.linear(F.silu(gate) * up, dw), k, v


def expert_joint(
    x: Tensor, cos: Tensor, sin: Tensor, kp: Tensor, vp: Tensor, mask: Tensor, n1w: Tensor, qkvw: Tensor,
    ow: Tensor, n2w: Tensor, guw: Tensor, dw: Tensor, *, heads: int, kvh: int, hd: int, eps: float,
    attn: tuple[str, ...] = (),
) -> Tensor:  # fmt: skip
    """Expert layer attending to [the backbone layer's own K/V (expanded), the action tokens' K/V].
    ``attn`` ``("triton",)``: through plug_vla.accel.kernels, ``("triton-attn",)``: its attention
    kernel only; then the prefix K/V come unexpanded, ``mask`` is the prefix's (B, P) additive mask
    and the kernel applies the action tokens' causal mask."""
    b, n, _ = x.shape
    if attn in KERNEL_MODES:
        mm = _products(attn)
        qkv = mm(x, qkvw, norm=n1w, eps=eps)
        q, k, v = (t.unflatten(-1, (-1, hd)) for t in qkv.split([heads * hd, kvh * hd, kvh * hd], -1))
        o = K.expert_attention(
            q, kp, vp, mask, cos[:, 0].expand(b, -1, -1), sin[:, 0].expand(b, -1, -1), k, v
        )
        return _mlp_block(mm(o, ow, res=x), n2w, guw, dw, eps, mm)
    q, k, v = F.linear(rms(x, n1w, eps), qkvw).split([heads * hd, kvh * hd, kvh * hd], -1)
    q = apply_rope(q.reshape(b, n, heads, hd).transpose(1, 2), cos, sin)
    k = k.reshape(b, n, kvh, hd).transpose(1, 2)
    v = v.reshape(b, n, kvh, hd).transpose(1, 2)
    g = heads // kvh
    kk = torch.cat([kp, expand(apply_rope(k, cos, sin), g)], 2)
    vv = torch.cat([vp, expand(v, g)], 2)
    o = attend(q, kk, vv, mask, attn)
    x = x + F.linear(o.transpose(1, 2).reshape(b, n, heads * hd), ow)
    gate, up = F.linear(rms(x, n2w, eps), guw).chunk(2, -1)
    return x + F.linear(F.silu(gate) * up, dw)


def expert_cross(
    x: Tensor, cos: Tensor, sin: Tensor, kc: Tensor, vc: Tensor, mask: Tensor, n1w: Tensor, qw: Tensor,
    ow: Tensor, n2w: Tensor, guw: Tensor, dw: Tensor, *, heads: int, hd: int, eps: float,
    attn: tuple[str, ...] = (),
) -> Tensor:  # fmt: skip
    """Expert layer cross-attending to its projected (and expanded) prefix K/V (``("triton",)``:
    unexpanded, through plug_vla.accel.kernels, as in ``expert_joint``)."""
    b, n, _ = x.shape
    if attn in KERNEL_MODES:
        mm = _products(attn)
        q = mm(x, qw, norm=n1w, eps=eps).unflatten(-1, (heads, hd))
        o = K.expert_attention(q, kc, vc, mask, cos[:, 0].expand(b, -1, -1), sin[:, 0].expand(b, -1, -1))
        return _mlp_block(mm(o, ow, res=x), n2w, guw, dw, eps, mm)
    q = apply_rope(F.linear(rms(x, n1w, eps), qw).view(b, n, heads, hd).transpose(1, 2), cos, sin)
    o = attend(q, kc, vc, mask, attn)
    x = x + F.linear(o.transpose(1, 2).reshape(b, n, heads * hd), ow)
    gate, up = F.linear(rms(x, n2w, eps), guw).chunk(2, -1)
    return x + F.linear(F.silu(gate) * up, dw)


KERNEL_MODES = (("triton",), ("triton-attn",))  # expert ``attn`` values served by accel.kernels


def _products(attn: tuple[str, ...]) -> Callable[..., Tensor]:
    """The expert's products: the skinny-GEMM kernel, or (``triton-attn``) the same arithmetic in
    PyTorch ops for inductor to fuse around cuBLAS."""
    return K.skinny_linear if attn == ("triton",) else K.linear_reference


def _mlp_block(
    x: Tensor, n2w: Tensor, guw: Tensor, dw: Tensor, eps: float, mm: Callable[..., Tensor]
) -> Tensor:
    """A layer's SwiGLU block through ``mm`` (the expert's and, with ``llm_kernels``, the LLM's); with
    the skinny-GEMM kernel the norm and SwiGLU run inside the gate|up product and the residual
    inside the down product."""
    return mm(mm(x, guw, gated=True, norm=n2w, eps=eps), dw, res=x)


def suffix_in(x: Tensor, c: Tensor, aw: Tensor, ab: Tensor, taw: Tensor, tow: Tensor, tob: Tensor) -> Tensor:
    """Noisy actions -> action-time tokens; ``c`` is the time code's share of the first MLP layer."""
    a = F.linear(x.to(aw.dtype), aw, ab)
    return F.linear(F.silu(F.linear(a, taw) + c), tow, tob)


def suffix_out(x: Tensor, nw: Tensor, w: Tensor, b: Tensor, *, eps: float) -> Tensor:
    return F.linear(rms(x, nw, eps), w, b).float()


def pixel_shuffle(x: Tensor, s: int) -> Tensor:
    """transformers' SmolVLMConnector.pixel_shuffle."""
    b, n, c = x.shape
    h = w = int(n**0.5)
    x = x.view(b, h, w // s, c * s).permute(0, 2, 1, 3)
    x = x.reshape(b, w // s, h // s, c * s * s).permute(0, 2, 1, 3)
    return x.reshape(b, n // (s * s), c * s * s)


def vision_stack(x: Tensor, layers: list[tuple[Tensor, ...]], *, layer: Callable[..., Tensor]) -> Tensor:
    """Every encoder layer through ``layer`` (``vision_layer`` with its constants bound)."""
    for lp in layers:
        x = layer(x, *lp)
    return x


def llm_stack(
    x: Tensor, cos: Tensor, sin: Tensor, mask: Tensor, layers: list[tuple[Tensor, ...]],
    last: tuple[Tensor, Tensor], *, layer: Callable[..., Any], kv_layer: Callable[..., Any],
) -> list[tuple[Tensor, Tensor]]:  # fmt: skip
    """Every LLM layer over the prefix; each layer's (K, V), the last layer's alone."""
    kv = []
    for lp in layers:
        x, k, v = layer(x, cos, sin, mask, *lp)
        kv.append((k, v))
    kv.append(kv_layer(x, cos, sin, *last))
    return kv


def expert_stack(
    x: Tensor, c: Tensor, rope: tuple[Tensor, Tensor], rel_rope: tuple[Tensor, Tensor],
    kvs: list[tuple[Tensor, Tensor]], joint: Tensor, cross: Tensor, layers: list[tuple[Tensor, ...]],
    pin: tuple[Tensor, ...], pout: tuple[Tensor, ...], *, kinds: tuple[str, ...],
    joint_layer: Callable[..., Tensor], cross_layer: Callable[..., Tensor], head_in: Callable[..., Tensor],
    head_out: Callable[..., Tensor],
) -> Tensor:  # fmt: skip
    """One velocity evaluation: action-time tokens, every expert layer, the output projection."""
    e = head_in(x, c, *pin)
    for i, kind in enumerate(kinds):
        k, v = kvs[i]
        if kind == "joint":
            e = joint_layer(e, *rope, k, v, joint, *layers[i])
        else:
            e = cross_layer(e, *rel_rope, k, v, cross, *layers[i])
    return head_out(e, *pout)


# ---------------------------------------------------------------------------------------------
# The engine
# ---------------------------------------------------------------------------------------------

PARTS = ("vision", "llm", "expert", "suffix")  # what ``compile`` may name


@dataclass
class ChunkGraphs:
    """A chunk as two CUDA graphs, the vision stage and the rest: ``predict`` replays vision as soon
    as the frames are up and stages the instruction, state and noise while it runs."""

    vision: Any  # torch.cuda.CUDAGraph
    rest: Any

    def replay(self) -> None:
        self.vision.replay()
        self.rest.replay()


@dataclass
class Affine:
    """Per-dim ``(x - shift) / scale`` of a plain vector (no rotation / relative transforms)."""

    shift: Tensor
    scale: Tensor
    raw_dim: int


def _plain_affine(embodiment: Any, group: str, width: int, device: torch.device) -> Affine | None:
    keys = embodiment.state_keys() if group == "state" else embodiment.action_keys()
    if embodiment.derived_keys() or any(
        k.rotation is not None or k.relative_to is not None or k.stepwise or k.start != 0 for k in keys
    ):
        return None
    if len({k.key for k in keys}) != len(keys):
        return None
    norms = embodiment.require_stats()
    shift, scale = [], []
    for k in keys:
        n = norms[f"{group}:{k.slice_name}"]
        shift.append(n.shift.reshape(-1))
        scale.append(n.scale.reshape(-1))
    sh, sc = torch.cat(shift), torch.cat(scale)
    return Affine(sh.to(device), sc.to(device), int(sh.numel()))


class SmolVLAEngine:
    """Fast inference and training of a SmolVLA-class ``VLAPolicy`` (see the module docstring).

    ``dtype`` is the compute dtype (weights are packed into it; the Euler state stays float32).
    ``compile`` wraps each layer function in ``torch.compile`` (True: all; or some of ``PARTS``);
    ``compile_scope="stage"`` compiles each stage instead (the vision tower, the LLM over the prefix,
    one velocity evaluation) as one graph, so inductor fuses across layer boundaries and a chunk
    launches fewer kernels (the layers are unrolled: longer compiles). ``compile_mode`` is inductor's
    mode (e.g. ``max-autotune-no-cudagraphs``: Triton GEMM templates tried beside cuBLAS, with the
    pointwise work after a matmul fused into it; the chunk's own CUDA graph replaces inductor's).
    ``expert_attention`` restricts the expert layers' SDPA to the named backends (``SDPA_BACKENDS``;
    a constant of the layer functions, so each choice is its own compiled graph).
    ``expert_kernels="triton"`` runs the expert layers through plug_vla.accel.kernels instead (one
    attention kernel per layer with RoPE and masks inside, skinny GEMMs with SwiGLU fused): fewer,
    fuller kernels in the denoising loop; ``"triton-attn"`` the attention kernel only (products on
    cuBLAS); ``llm_kernels=True`` the LLM prefix's products the same way (norms, SwiGLU and
    residuals inside); inference only (the kernels have no backward).

    ``predict`` takes host numpy images (H, W, 3) or (3, H, W) uint8, the raw state and the
    instruction, and returns host numpy actions (H, raw action dim); ``capture()`` records it as
    two CUDA graphs (``ChunkGraphs``: vision, then the rest).
    """

    def __init__(
        self,
        policy: Any,
        *,
        dtype: torch.dtype = torch.bfloat16,
        compile: bool | Iterable[str] = False,
        compile_scope: str = "layer",
        compile_backend: str = "inductor",
        compile_mode: str | None = None,
        expert_attention: Iterable[str] = (),
        expert_kernels: str = "torch",
        llm_kernels: bool = False,
        text_len: int | None = None,
    ) -> None:
        from plug_vla.backbones.smolvlm import SmolVLMBackbone
        from plug_vla.heads.flow import FlowHead

        bb, head, emb = policy.backbone, policy.head, policy.embodiment
        if not isinstance(bb, SmolVLMBackbone) or not bb.smolvla:
            raise ContractError("SmolVLAEngine needs the smolvlm backbone with prefix 'smolvla'")
        if not isinstance(head, FlowHead) or not head.smolvla:
            raise ContractError("SmolVLAEngine needs the flow head with pattern 'smolvla'")
        self.policy, self.bb, self.head, self.emb = policy, bb, head, emb
        self.device = next(policy.parameters()).device
        self.dtype = dtype
        vc, tc, hc = bb.vlm.config.vision_config, bb.text_config, head.config
        self.cams = list(bb.schema.cameras)
        self.size = tuple(bb.image_size)
        self.patch, self.sf, self.tpc = bb.patch_size, bb.scale_factor, bb.tokens_per_camera
        self.text_len = int(text_len or bb.config.max_instruction_tokens or 48)
        n = len(self.cams) * self.tpc + self.text_len + 1
        self.n_prefix = n + (-n) % 8  # [images, text, padding, state]: aligned for fused attention
        self.state_slot = self.n_prefix - 1
        self.v_heads, self.v_eps = int(vc.num_attention_heads), float(vc.layer_norm_eps)
        self.heads, self.kvh = int(tc.num_attention_heads), int(tc.num_key_value_heads)
        self.hd, self.eps = int(bb.head_dim), float(tc.rms_norm_eps)
        self.rope_base = float((getattr(tc, "rope_parameters", None) or {}).get("rope_theta", 10_000.0))
        self.e_heads, self.e_kvh, self.e_hd = int(hc.heads), head.layers[0].kv_heads, int(hc.head_dim)
        self.e_eps, self.e_base = float(hc.norm_eps), float(hc.rope_base)
        self.kinds = [layer.kind for layer in head.layers]
        self.source = list(head.source_layer)
        self.horizon, self.a_dim, self.width = head.horizon, head.action_dim, int(hc.width)
        self.num_steps = int(hc.num_steps)
        # lerobot scales image embeddings by sqrt(C) rounded to their dtype, text ones by the float;
        # a Python number, so the chunk makes no host-to-device copy (CUDA graphs refuse them)
        self.img_scale = float(torch.tensor(math.sqrt(bb.feature_dim), dtype=dtype))
        mean, std = bb.mean_std
        self.mean = torch.tensor(mean, device=self.device).view(1, 3, 1, 1)
        self.std = torch.tensor(std, device=self.device).view(1, 3, 1, 1)
        self.state_aff = _plain_affine(emb, "state", emb.model_state_dim, self.device)
        self.action_aff = _plain_affine(emb, "action", emb.model_action_dim, self.device)
        if self.state_aff is None or self.action_aff is None:
            raise ContractError(
                "SmolVLAEngine handles plain (non-rotation, non-relative) state and action keys"
            )
        if compile_scope not in ("layer", "stage"):
            raise ValueError(f"compile_scope must be 'layer' or 'stage', got {compile_scope!r}")
        self.scope, self.backend, self.mode = compile_scope, compile_backend, compile_mode
        self.expert_attention = tuple(expert_attention)
        if set(self.expert_attention) - set(SDPA_BACKENDS):
            raise ValueError(
                f"expert_attention: unknown SDPA backends {sorted(set(self.expert_attention) - set(SDPA_BACKENDS))}; "
                f"known: {', '.join(SDPA_BACKENDS)}"
            )
        if expert_kernels not in ("torch", "triton", "triton-attn"):
            raise ValueError(
                f"expert_kernels must be 'torch', 'triton' or 'triton-attn', got {expert_kernels!r}"
            )
        if expert_kernels != "torch" and self.expert_attention:
            raise ValueError(
                f"expert_kernels={expert_kernels!r} brings its own attention: leave expert_attention empty"
            )
        self.expert_kernels = expert_kernels
        self.llm_kernels = bool(llm_kernels)
        self._functions(compile)
        self._pack_cache: dict[tuple[Any, ...], tuple[Any, Tensor]] = {}
        self.refresh()
        self.graph: ChunkGraphs | None = None
        self._bufs: dict[str, Tensor] | None = None
        self._staged_text: str | None = None  # the instruction whose ids the device buffers hold
        self.gen = torch.Generator(device=self.device).manual_seed(0)

    @property
    def kernels(self) -> bool:
        """Whether the expert layers run through plug_vla.accel.kernels."""
        return self.expert_kernels != "torch"

    # -- setup ---------------------------------------------------------------------------------
    def _functions(self, compile: bool | Iterable[str]) -> None:
        parts = set(PARTS) if compile is True else set() if compile is False else set(compile)
        if parts - set(PARTS):
            raise ValueError(
                f"compile: unknown parts {sorted(parts - set(PARTS))}; parts: {', '.join(PARTS)}"
            )
        if parts:  # one graph per (shape, grad mode) of each layer kind: more than dynamo's default 8
            cfg = torch._dynamo.config
            for name in ("recompile_limit", "cache_size_limit"):
                if hasattr(cfg, name):
                    setattr(cfg, name, max(getattr(cfg, name), 64))

        mode = {"mode": self.mode} if self.mode and self.backend == "inductor" else {}

        def bind(part: str, fn: Callable[..., Any], **kw: Any) -> Callable[..., Any]:
            # compile the module-level function itself: its code object keys the compile cache, and
            # the constant keyword arguments become guards
            f = (
                torch.compile(fn, dynamic=False, fullgraph=True, backend=self.backend, **mode)
                if part in parts
                else fn
            )
            return lambda *args: f(*args, **kw)

        # "layer" scope: each layer function compiled, the stacks plain Python loops over them;
        # "stage" scope: the layer functions plain, each stack compiled (fused across layers). The
        # per-layer functions serve training's state-token path in both.
        stage = self.scope == "stage"
        stage_parts, parts = (parts, set()) if stage else (set(), parts)
        kw = {"heads": self.heads, "kvh": self.kvh, "hd": self.hd, "eps": self.eps}
        ekw = {
            "heads": self.e_heads,
            "hd": self.e_hd,
            "eps": self.e_eps,
            "attn": (self.expert_kernels,) if self.kernels else self.expert_attention,
        }
        self.f_vis = bind("vision", vision_layer, heads=self.v_heads, eps=self.v_eps)
        self.f_llm = bind("llm", llm_layer, **kw, kernels=self.llm_kernels)
        self.f_llm_kv = bind("llm", llm_kv, kvh=self.kvh, hd=self.hd, eps=self.eps, kernels=self.llm_kernels)
        self.f_state = bind("llm", llm_state_layer, **kw)
        self.f_joint = bind("expert", expert_joint, kvh=self.e_kvh, **ekw)
        self.f_cross = bind("expert", expert_cross, **ekw)
        self.f_in = bind("suffix", suffix_in)
        self.f_out = bind("suffix", suffix_out, eps=self.e_eps)
        parts = stage_parts
        self.s_vis = bind("vision", vision_stack, layer=self.f_vis)
        self.s_llm = bind("llm", llm_stack, layer=self.f_llm, kv_layer=self.f_llm_kv)
        self.s_exp = bind("expert", expert_stack, kinds=tuple(self.kinds), joint_layer=self.f_joint,
                          cross_layer=self.f_cross, head_in=self.f_in, head_out=self.f_out)  # fmt: skip

    def packs(self, cache_frozen: bool = False) -> dict[str, Any]:
        """Weights in the compute dtype, fused where layers concatenate projections. Differentiable
        (``torch.cat`` / ``.to``) so a training step builds them from the live parameters.
        ``cache_frozen``: a packed tensor made only of frozen parameters is built once and reused
        while its sources are unchanged (same storage, dtype and version): a training step with the
        VLM frozen then packs only the expert."""
        dt = self.dtype
        cache = self._pack_cache if cache_frozen else None

        def c(*ts: Tensor, make: Callable[[], Tensor] | None = None) -> Tensor:
            def build() -> Tensor:
                return make() if make is not None else (torch.cat(ts, 0) if len(ts) > 1 else ts[0]).to(dt)

            if cache is None or any(t.requires_grad for t in ts):
                return build()
            key = (make is not None, *(id(t) for t in ts))
            stamp = tuple((t.data_ptr(), t.dtype, t._version) for t in ts)
            hit = cache.get(key)
            if hit is None or hit[0] != stamp:
                with torch.no_grad():
                    hit = cache[key] = (stamp, build())
            return hit[1]

        m = self.bb.vlm.model
        vm = m.vision_model
        pe = vm.embeddings.patch_embedding
        n_side = self.size[0] // self.patch
        p: dict[str, Any] = {
            "patch_w": c(pe.weight.reshape(pe.weight.shape[0], -1)),
            "patch_b": c(pe.bias),
            "pos": c(
                vm.embeddings.position_embedding.weight,
                make=lambda: vm.embeddings.position_embedding(self._vision_positions(n_side)).to(dt),
            ),
            "post": (c(vm.post_layernorm.weight), c(vm.post_layernorm.bias)),
            "conn": c(m.connector.modality_projection.proj.weight),
            "embed": c(self.bb.language_model.get_input_embeddings().weight),
        }
        p["vis"] = [
            (
                c(L.layer_norm1.weight),
                c(L.layer_norm1.bias),
                c(L.self_attn.q_proj.weight, L.self_attn.k_proj.weight, L.self_attn.v_proj.weight),
                c(L.self_attn.q_proj.bias, L.self_attn.k_proj.bias, L.self_attn.v_proj.bias),
                c(L.self_attn.out_proj.weight),
                c(L.self_attn.out_proj.bias),
                c(L.layer_norm2.weight),
                c(L.layer_norm2.bias),
                c(L.mlp.fc1.weight),
                c(L.mlp.fc1.bias),
                c(L.mlp.fc2.weight),
                c(L.mlp.fc2.bias),
            )  # fmt: skip
            for L in vm.encoder.layers
        ]
        llm = []
        for L in self.bb.language_model.layers:
            a, mlp = L.self_attn, L.mlp
            llm.append(
                (
                    c(L.input_layernorm.weight),
                    c(a.q_proj.weight, a.k_proj.weight, a.v_proj.weight),
                    c(a.o_proj.weight),
                    c(L.post_attention_layernorm.weight),
                    c(mlp.gate_proj.weight, mlp.up_proj.weight),
                    c(mlp.down_proj.weight),
                )  # fmt: skip
            )
        p["llm"] = llm
        last = self.bb.language_model.layers[-1]
        p["llm_last"] = (
            c(last.input_layernorm.weight),
            c(last.self_attn.k_proj.weight, last.self_attn.v_proj.weight),
        )
        h = self.head
        exp = []
        for L in h.layers:
            common = (
                c(L.o.weight),
                c(L.norm2.weight),
                c(L.mlp.gate.weight, L.mlp.up.weight),
                c(L.mlp.down.weight),
            )
            if L.kind == "joint":
                exp.append((c(L.norm1.weight), c(L.q.weight, L.k.weight, L.v.weight), *common))
            else:
                exp.append((c(L.norm1.weight), c(L.q.weight), *common))
        p["exp"] = exp
        p["exp_kv"] = [
            None if L.kind == "joint" else (c(L.prefix_kv.k.weight), c(L.prefix_kv.v.weight))
            for L in h.layers
        ]
        w = self.width
        tin = h.time_mlp[0]
        p["state"] = (c(h.state_proj.weight), c(h.state_proj.bias))
        p["in"] = (c(h.action_in.weight), c(h.action_in.bias), c(tin.weight[:, :w]), c(h.time_mlp[2].weight),
                   c(h.time_mlp[2].bias))  # fmt: skip
        p["time_w"] = (tin.weight[:, w:], tin.bias)  # float32 math, cast per step
        p["out"] = (c(h.norm.weight), c(h.action_out.weight), c(h.action_out.bias))
        return p

    def _vision_positions(self, n_side: int) -> Tensor:
        """transformers' bucketized patch position ids for a full (unpadded) image."""
        dev = self.device
        bounds = torch.arange(1 / n_side, 1.0, 1 / n_side, device=dev)
        frac = (torch.arange(n_side, device=dev, dtype=torch.float32) * (1.0 / n_side)).clamp(max=1.0 - 1e-6)
        bucket = torch.bucketize(frac, bounds, right=True)
        return (bucket[:, None] * n_side + bucket[None, :]).reshape(-1)

    @torch.no_grad()
    def refresh(self) -> None:
        """Re-pack the weights (after the policy's parameters changed) and the per-step constants."""
        self.P = self.packs()
        dt = -1.0 / self.num_steps
        self.times = [1.0 + k * dt for k in range(self.num_steps)]
        self.c_steps = [self._time_share(torch.full((1,), t, device=self.device), self.P) for t in self.times]
        rel = torch.arange(self.horizon, device=self.device)[None]
        self.rel_rope = rope_tables(rel, self.e_hd, self.e_base)
        causal = torch.ones(self.horizon, self.horizon, dtype=torch.bool, device=self.device).tril()
        self.causal_add = self._additive(causal)[None, None]

    def _time_share(self, t: Tensor, p: Mapping[str, Any]) -> Tensor:
        """(B,) times -> (B, 1, width): the time code through its half of the first time-MLP layer."""
        w, b = p["time_w"]
        te = time_code(t, self.width, self.head.config.min_period, self.head.config.max_period)
        return F.linear(te.to(w.dtype), w, b).to(self.dtype)[:, None]

    def _additive(self, allowed: Tensor) -> Tensor:
        return torch.zeros(allowed.shape, dtype=self.dtype, device=allowed.device).masked_fill(
            ~allowed, torch.finfo(self.dtype).min
        )

    # -- the network -------------------------------------------------------------------------
    def pixels(self, images: Tensor, cam_mask: Tensor, hwc: bool) -> Tensor:
        """(B, cams, 3, H, W) or (B, cams, H, W, 3) uint8 -> (B * cams, 3, S, S) normalized pixels."""
        x = images.flatten(0, 1)
        if hwc:
            x = x.permute(0, 3, 1, 2)
        x = resize_images(x, self.size, self.bb.resize_mode, self.bb.interpolation)
        x = x * cam_mask.flatten().to(x.dtype).view(-1, 1, 1, 1)
        return ((x - self.mean) / self.std).to(self.dtype)

    def vision(self, pixels: Tensor, p: Mapping[str, Any], batch: int) -> Tensor:
        """Normalized pixels -> (B, cams * tokens_per_camera, hidden) image embeddings."""
        n, s = pixels.shape[0], self.size[0] // self.patch
        x = pixels.view(n, 3, s, self.patch, s, self.patch).permute(0, 2, 4, 1, 3, 5).reshape(n, s * s, -1)
        x = F.linear(x, p["patch_w"], p["patch_b"]) + p["pos"]
        x = self.s_vis(x, p["vis"])
        x = F.layer_norm(x, (x.shape[-1],), *p["post"], self.v_eps)
        x = F.linear(pixel_shuffle(x, self.sf), p["conn"])
        return x.reshape(batch, -1, x.shape[-1])

    def prefix_embeds(
        self, feats: Tensor, ids: Tensor, text_mask: Tensor, cam_mask: Tensor, p: Mapping[str, Any],
        state_emb: Tensor | None,
    ) -> tuple[Tensor, Tensor]:  # fmt: skip
        """[images, text, padding, state] embeddings (B, N, C) and validity (B, N); a zero state
        token when ``state_emb`` is None (its slot is replaced later)."""
        b, c = feats.shape[0], feats.shape[-1]
        img = feats * self.img_scale
        txt = F.embedding(ids, p["embed"]) * math.sqrt(c)
        n_pad = self.state_slot - img.shape[1] - txt.shape[1]
        st = state_emb if state_emb is not None else torch.zeros(b, 1, c, dtype=img.dtype, device=img.device)
        x = torch.cat([img, txt.to(img.dtype), img.new_zeros(b, n_pad, c), st.to(img.dtype)], 1)
        valid = torch.cat(
            [
                cam_mask.repeat_interleave(self.tpc, 1),
                text_mask,
                torch.zeros(b, n_pad, dtype=torch.bool, device=ids.device),
                torch.ones(b, 1, dtype=torch.bool, device=ids.device),
            ],
            1,
        )
        return x, valid

    def prefix_mask(self, valid: Tensor) -> Tensor:
        """Additive (B, 1, N, N): prefix rows see the valid prefix (not the state); the state row all."""
        n = valid.shape[1]
        is_state = torch.arange(n, device=valid.device) == self.state_slot  # no host copy (CUDA graphs)
        rows = torch.where(is_state[None, :, None], valid[:, None, :], (valid & ~is_state)[:, None, :])
        return self._additive(rows)[:, None]

    def prefix_kv(
        self, x: Tensor, valid: Tensor, p: Mapping[str, Any]
    ) -> tuple[list[tuple[Tensor, Tensor]], Tensor]:
        """Every LLM layer's (K, V) over the prefix with the state token; and the actions' first position."""
        pos = (valid.long().cumsum(1) - 1).clamp_min(0)
        cos, sin = rope_tables(pos, self.hd, self.rope_base)
        mask = self.prefix_mask(valid)
        return self.s_llm(x, cos, sin, mask, p["llm"][:-1], p["llm_last"]), valid.sum(1)

    def state_kv(
        self, s: Tensor, kv: list[tuple[Tensor, Tensor]], valid: Tensor, p: Mapping[str, Any]
    ) -> list[tuple[Tensor, Tensor]]:
        """Training with a frozen LLM: the state token (with gradients) through the LLM over the
        prefix K/V computed without them; returns the K/V with the state slot replaced."""
        pos = (valid.long().sum(1, keepdim=True) - 1).clamp_min(0)
        cos, sin = rope_tables(pos, self.hd, self.rope_base)
        mask = self._additive(valid)[:, None, None, :]
        out = []
        for i, (k, v) in enumerate(kv):
            kp, vp = k[:, :, : self.state_slot], v[:, :, : self.state_slot]
            if i < len(kv) - 1:
                s, ks, vs = self.f_state(s, cos, sin, kp, vp, mask, *p["llm"][i])
            else:
                ks, vs = self.f_llm_kv(s, cos, sin, *p["llm_last"])
            out.append((torch.cat([kp, ks], 2), torch.cat([vp, vs], 2)))
        return out

    def context(
        self, kv: list[tuple[Tensor, Tensor]], valid: Tensor, next_pos: Tensor, p: Mapping[str, Any]
    ) -> dict[str, Any]:
        """What every denoising step reads: per expert layer its prefix K/V, masks, RoPE tables."""
        g = 1 if self.kernels else self.e_heads // self.e_kvh  # the kernels read grouped heads in place
        layers = []
        for i, kind in enumerate(self.kinds):
            k, v = kv[self.source[i]]
            if kind == "joint":
                layers.append((expand(k, g), expand(v, g)))
            else:
                b, h, n, d = k.shape
                wk, wv = p["exp_kv"][i]
                kc = F.linear(k.transpose(1, 2).reshape(b, n, h * d), wk).view(b, n, self.e_kvh, self.e_hd)
                vc = F.linear(v.transpose(1, 2).reshape(b, n, h * d), wv).view(b, n, self.e_kvh, self.e_hd)
                layers.append((expand(kc.transpose(1, 2), g), expand(vc.transpose(1, 2), g)))
        b = valid.shape[0]
        cross = self._additive(valid)[:, None, None, :]
        pos = next_pos[:, None] + torch.arange(self.horizon, device=valid.device)[None]
        rope = rope_tables(pos, self.e_hd, self.e_base)
        if self.kernels:  # one (B, P) additive mask; the kernel applies the causal one
            return {"kv": layers, "cross": cross[:, 0, 0], "joint": cross[:, 0, 0], "rope": rope}
        joint = torch.cat(
            [cross.expand(b, 1, self.horizon, -1), self.causal_add.expand(b, 1, -1, -1)], -1
        ).contiguous()
        return {"kv": layers, "cross": cross, "joint": joint, "rope": rope}

    def velocity(self, x: Tensor, c: Tensor, ctx: Mapping[str, Any], p: Mapping[str, Any]) -> Tensor:
        return self.s_exp(x, c, ctx["rope"], self.rel_rope, ctx["kv"], ctx["joint"], ctx["cross"],
                          p["exp"], p["in"], p["out"])  # fmt: skip

    # -- inference -----------------------------------------------------------------------------
    def chunk(
        self, images: Tensor, cam_mask: Tensor, ids: Tensor, text_mask: Tensor, state_raw: Tensor, noise: Tensor,
        *, hwc: bool = False, stop: str | None = None, feats: Tensor | None = None,
    ) -> Tensor:  # fmt: skip
        """Device tensors in, raw actions (B, H, raw action dim) float32 out. ``stop``: "vision" or
        "prefix" ends early (for the per-stage timings); ``feats``: the vision stage's output, given."""
        p, b = self.P, images.shape[0]
        if feats is None:
            feats = self.vision(self.pixels(images, cam_mask, hwc), p, b)
        if stop == "vision":
            return feats
        st = self.state_aff
        s_norm = F.pad((state_raw.float() - st.shift) / st.scale, (0, self.emb.model_state_dim - st.raw_dim))
        s = F.linear(s_norm.to(self.dtype), *p["state"])[:, None]
        x, valid = self.prefix_embeds(feats, ids, text_mask, cam_mask, p, s)
        kv, next_pos = self.prefix_kv(x, valid, p)
        ctx = self.context(kv, valid, next_pos, p)
        if stop == "prefix":
            return ctx["kv"][-1][0]
        a = noise.float()
        dt = -1.0 / self.num_steps
        for k in range(self.num_steps):
            a = a + dt * self.velocity(a, self.c_steps[k], ctx, p)
        aff = self.action_aff
        return a[..., : aff.raw_dim] * aff.scale + aff.shift

    def tokens(self, instruction: str) -> tuple[list[int], int]:
        """The instruction's text ids padded to ``text_len`` and their count."""
        ids = self.bb.token_ids(instruction)[len(self.cams) * self.tpc :]
        ids = ids[: self.text_len]
        return ids + [self.bb.pad_id] * (self.text_len - len(ids)), len(ids)

    def _ensure_buffers(self, images: Mapping[str, np.ndarray]) -> None:
        shapes = [np.asarray(images[c.name]).shape for c in self.cams]
        hwc = all(len(s) == 3 and s[-1] == 3 and s[0] != 3 for s in shapes)
        if self._bufs is not None and self._bufs_key == (tuple(shapes), hwc):
            return
        if len(set(shapes)) != 1:
            raise ContractError(f"SmolVLAEngine: cameras must share one shape, got {shapes}")
        dev, pin = self.device, self.device.type == "cuda"
        shape = (1, len(self.cams), *shapes[0])

        def host(*a: Any, **k: Any) -> Tensor:
            return torch.zeros(*a, **k, pin_memory=pin)

        self._bufs = {
            "h_img": host(shape, dtype=torch.uint8), "img": torch.zeros(shape, dtype=torch.uint8, device=dev),
            "h_ids": host((1, self.text_len), dtype=torch.long),
            "ids": torch.zeros(1, self.text_len, dtype=torch.long, device=dev),
            "h_tmask": host((1, self.text_len), dtype=torch.bool),
            "tmask": torch.zeros(1, self.text_len, dtype=torch.bool, device=dev),
            "cmask": torch.ones(1, len(self.cams), dtype=torch.bool, device=dev),
            "h_state": host((1, self.state_aff.raw_dim), dtype=torch.float32),
            "state": torch.zeros(1, self.state_aff.raw_dim, device=dev),
            "noise": torch.randn(1, self.horizon, self.a_dim, device=dev),
            "out": torch.zeros(1, self.horizon, self.action_aff.raw_dim, device=dev),
            "h_out": host((1, self.horizon, self.action_aff.raw_dim), dtype=torch.float32),
            "feats": torch.zeros(1, len(self.cams) * self.tpc, self.P["conn"].shape[0], dtype=self.dtype, device=dev),
        }  # fmt: skip
        self._bufs_key = (tuple(shapes), hwc)
        self._staged_text = None
        self._hwc = hwc
        self.graph = None

    @property
    def _staged(self) -> dict[str, Tensor]:
        """The static device (and pinned host) buffers, once an observation was staged."""
        if self._bufs is None:
            raise RuntimeError("stage one observation first")
        return self._bufs

    def _on_buffers(self, **kw: Any) -> Tensor:
        """``chunk`` on the static device buffers (what the CUDA graphs record)."""
        b = self._staged
        return self.chunk(
            b["img"], b["cmask"], b["ids"], b["tmask"], b["state"], b["noise"], hwc=self._hwc, **kw
        )

    def run_static(self, stop: str | None = None) -> Tensor:
        """One chunk (or its first stages) from the static device buffers, into ``out``."""
        r = self._on_buffers(stop=stop)
        if stop is None:
            self._staged["out"].copy_(r)
        return r

    def run_vision(self) -> None:
        """The chunk's vision stage from the uploaded frames into ``feats`` (the first graph)."""
        self._staged["feats"].copy_(self._on_buffers(stop="vision"))

    def run_rest(self) -> None:
        """The rest of the chunk from ``feats`` into ``out`` (the second graph)."""
        self._staged["out"].copy_(self._on_buffers(feats=self._staged["feats"]))

    def stage(
        self,
        images: Mapping[str, np.ndarray],
        state: np.ndarray,
        instruction: str,
        noise: Tensor | None = None,
    ) -> None:
        """Host inputs -> the static device buffers (uint8 images, padded ids, raw state, noise)."""
        self.stage_frames(images)
        self.stage_rest(state, instruction, noise)

    def stage_frames(self, images: Mapping[str, np.ndarray]) -> None:
        """The frames into pinned memory and up: all the vision stage needs."""
        self._ensure_buffers(images)
        b = self._staged
        hi = b["h_img"].numpy()
        for i, cam in enumerate(self.cams):  # each camera's upload overlaps the next one's host copy
            # numpy's single-threaded copy: torch's threaded one stalls when the host's cores are busy
            hi[0, i] = images[cam.name]
            b["img"][0, i].copy_(b["h_img"][0, i], non_blocking=True)

    def stage_rest(self, state: np.ndarray, instruction: str, noise: Tensor | None = None) -> None:
        """The instruction's ids (unless unchanged), the raw state and the noise, up."""
        b = self._staged
        if instruction != self._staged_text:  # the device buffers already hold the last one's ids
            ids, n = self.tokens(instruction)
            b["h_ids"][0] = torch.tensor(ids)
            b["h_tmask"][0] = torch.arange(self.text_len) < n
            for k in ("ids", "tmask"):
                b[k].copy_(b["h_" + k], non_blocking=True)
            self._staged_text = instruction
        b["h_state"].numpy()[0] = np.asarray(state, dtype=np.float32).reshape(-1)[: self.state_aff.raw_dim]
        b["state"].copy_(b["h_state"], non_blocking=True)
        if noise is not None:
            b["noise"].copy_(noise.reshape(b["noise"].shape), non_blocking=True)
        else:
            b["noise"].normal_(generator=self.gen)

    @torch.no_grad()
    def predict(
        self,
        images: Mapping[str, np.ndarray],
        state: np.ndarray,
        instruction: str,
        noise: Tensor | None = None,
    ) -> np.ndarray:
        """Host uint8 images (camera name -> (H, W, 3) or (3, H, W)), raw state and instruction ->
        host raw actions (H, raw action dim). Runs the CUDA graphs when they were captured: vision's
        first, then the rest of the inputs are staged while it runs, then the rest of the chunk."""
        self.stage_frames(images)
        b = self._staged
        if self.graph is not None:
            self.graph.vision.replay()
            self.stage_rest(state, instruction, noise)
            self.graph.rest.replay()
        else:
            self.stage_rest(state, instruction, noise)
            self.run_static()
        b["h_out"].copy_(b["out"], non_blocking=True)
        if self.device.type == "cuda":
            torch.cuda.current_stream().synchronize()
        return b["h_out"][0].numpy().copy()

    @torch.no_grad()
    def capture(self, stop: str | None = None, warmup: int = 3) -> Any:
        """Record one chunk (or, with ``stop``, its first stages as one graph) from the staged buffers.
        Call after one ``stage``/``predict``. ``stop=None`` records the chunk as ``ChunkGraphs``
        (vision, then the rest), which then serve ``predict``."""
        if self._bufs is None:
            raise RuntimeError("stage one observation before capturing")
        parts: list[Callable[[], Any]] = (
            [self.run_vision, self.run_rest] if stop is None else [lambda: self.run_static(stop)]
        )
        s = torch.cuda.Stream()
        s.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(s):
            for _ in range(warmup):
                for part in parts:
                    part()
        torch.cuda.current_stream().wait_stream(s)
        graphs = []
        for part in parts:
            g = torch.cuda.CUDAGraph()
            with torch.cuda.graph(g):
                part()
            graphs.append(g)
        if stop is not None:
            return graphs[0]
        self.graph = ChunkGraphs(*graphs)
        return self.graph

    # -- training ------------------------------------------------------------------------------
    def loss(
        self, images: Tensor, cam_mask: Tensor, ids: Tensor, text_mask: Tensor, state_raw: Tensor,
        actions_raw: Tensor, is_pad: Tensor, *, full: bool = False, noise: Tensor | None = None,
        time: Tensor | None = None, hwc: bool = False,
    ) -> Tensor:  # fmt: skip
        """The flow-matching loss of one batch (device tensors, raw state/actions): lerobot's
        ``SmolVLAPolicy.forward`` for the same noise and time. ``full``: gradients into the VLM too."""
        if self.kernels or self.llm_kernels:
            raise ContractError(
                "SmolVLAEngine(expert_kernels=..., llm_kernels=...) is for inference: train with the defaults"
            )
        p = self.packs(cache_frozen=True)
        b = images.shape[0]
        st, aff = self.state_aff, self.action_aff
        s_norm = F.pad((state_raw.float() - st.shift) / st.scale, (0, self.emb.model_state_dim - st.raw_dim))
        a_norm = F.pad((actions_raw.float() - aff.shift) / aff.scale, (0, self.a_dim - aff.raw_dim))
        s = F.linear(s_norm.to(self.dtype), *p["state"])[:, None]
        with torch.set_grad_enabled(full and torch.is_grad_enabled()):
            feats = self.vision(self.pixels(images, cam_mask, hwc), p, b)
            x, valid = self.prefix_embeds(feats, ids, text_mask, cam_mask, p, s if full else None)
            kv, next_pos = self.prefix_kv(x, valid, p)
        if not full:
            kv = self.state_kv(s, kv, valid, p)
        ctx = self.context(kv, valid, next_pos, p)
        hc = self.head.config
        if noise is None:
            noise = torch.randn(b, self.horizon, self.a_dim, device=images.device)
        if time is None:
            from plug_vla.heads.blocks import beta_sample

            time = (
                beta_sample((b,), hc.time_alpha, hc.time_beta, images.device) * (1.0 - hc.time_min)
                + hc.time_min
            )
        tt = time.view(b, 1, 1)
        x_t = tt * noise + (1.0 - tt) * a_norm
        v = self.velocity(x_t, self._time_share(time, p), ctx, p)
        w = (~is_pad).unsqueeze(-1).float().expand(-1, -1, aff.raw_dim)
        err = (v[..., : aff.raw_dim] - (noise - a_norm)[..., : aff.raw_dim]) ** 2
        return (err * w).sum() / w.sum().clamp_min(1.0)
