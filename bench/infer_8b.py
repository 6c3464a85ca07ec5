"""Inference latency at 8B scale (issue #9): Qwen3-VL-8B + OFT, Qwen3-VL-8B + FAST, GR00T head on layer 12.

Device command (one call on an H100, about 6-8 minutes; run(..., carry=[".whl"], timeout_s=590)):

    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/transformers-5.5.4-py3-none-any.whl .whl/tokenizers-0.22.2-*.whl && PYTHONPATH=/tmp/site python3 -c 'import transformers' && export PYTHONPATH=/tmp/site; set -o pipefail; PYTHONUNBUFFERED=1 python3 bench/infer_8b.py --out $OUT 2>&1 | tee $OUT/infer_8b.log

(transformers 5.5.4 / tokenizers 0.22.2 are the versions CI runs; if the wheels fail to import the
device's own transformers is used, and the log says which.) Fall-backs: ``--plan`` picks the
(case:variant) items, e.g. ``--plan a:eager,b:eager,c2b:eager`` drops every CUDA-graph and compile
variant; ``--build cuda`` builds on the GPU instead of meta + ``to_empty``; ``--profile a:static-graph``
writes torch.profiler tables (ops by host and by device time) and a gzipped chrome trace per item. CPU check of the same
code at tiny size: ``.venv/bin/python bench/infer_8b.py --tiny``.

What one timed call is: ``VLAPolicy.predict_action(raw_obs, instruction)``, i.e. host uint8 HWC
frames (LIBERO's two 256 px cameras) + the instruction string in, host numpy (H, 7) actions out;
batch 1, random-init weights of the real architectures (our Qwen3VLBackbone on transformers' own
Qwen3-VL classes, our OFT / FAST / GR00T heads), bf16, SDPA. CUDA events split each call into
``pre`` (host->device, GPU resize/normalize of the uint8 frames, tokenize, masks, positions),
``vision`` (the vision tower, via hooks on it), ``prefix`` (the LM over the prefix, embedding
merge and DeepStack included), ``head`` (the head's ``sample``: OFT's one pass, FAST's decode
loop, GR00T's 4 Euler steps) and ``post`` (device->host and the embodiment's decode).

Cases: ``a`` Qwen3-VL-8B + oft (two 224 px cameras, chunk 8, action dim 7: the LIBERO shapes),
``b`` the same backbone + fast (1 s chunk: H=10 at LIBERO's 10 fps; EOS is masked so each chunk
decodes exactly N tokens, N from ``--fast-tokens``), ``c2b`` / ``c8b`` the gr00t head (N1.7
preset) on layer 12 of Qwen3-VL-2B / -8B with the layers above dropped (``layers: 12``), 4
denoising steps, cross-attention K/V computed once per chunk (the head's own caching).

Variants: ``eager``; ``graph``: the head's inner network captured as CUDA graphs (OFT's
predict, GR00T's velocity; replayed per call / per step); ``compile``: the same function through
``torch.compile(mode="reduce-overhead")``; ``compile-lm``: ``graph`` plus every LM decoder layer
through ``torch.compile`` (regional compilation: one graph reused by all layers), with the LM's
attention switched from our K/V recorder back to plain SDPA, which is allowed for heads that do not
read layer K/V (the recorder's ``ContextVar.get`` is a dynamo graph break in every layer);
``static``: eager, through the backbone's static-shape path (``Qwen3VLBackbone.encode_static``:
instruction-only inputs cached, the vision tower's per-image attention as one batched SDPA instead
of a ``tolist`` split per block, index writes instead of boolean masks: no host sync in the tower
or the LLM); ``static-graph``: ``graph`` plus that path's vision tower and LLM prefix each replayed
as one CUDA graph (heads that read layer K/V excluded); ``compile-static-graph``: ``static-graph``
with compile-lm's compiled decoder layers and the static vision tower compiled as one graph, both
then captured (the elementwise work between matmuls fused, launched from graphs). A variant that fails is reported and skipped; compile items are aborted after ``--item-timeout-s``
and not started when they could run past ``--budget-s``.

Floors: weight bytes read per chunk / 3.35 TB/s (H100 SXM HBM3) and FLOPs (counted by
``torch.utils.flop_counter`` on one call) / 989 TFLOP/s (dense bf16 datasheet); with
``--ceilings`` also against the copy bandwidth and matmul rate measured on the card.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import platform
import signal
import sys
import time
import traceback
import warnings
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils._pytree import tree_flatten, tree_map, tree_unflatten

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # the device runs the bare working tree (no pip install -e)
    sys.path.insert(0, str(REPO))

from plug_vla.backbones.qwen3_vl import Qwen3VLBackbone  # noqa: E402
from plug_vla.compose.components import check_shapes, head_spec  # noqa: E402
from plug_vla.compose.policy import VLAPolicy  # noqa: E402
from plug_vla.core.config import bind  # noqa: E402
from plug_vla.core.contracts import Features, Observation  # noqa: E402
from plug_vla.embodiments.libero_franka import LiberoFranka, LiberoFrankaConfig  # noqa: E402
from plug_vla.heads.fast import FastHead  # noqa: E402
from plug_vla.heads.gr00t import CategoryLinear, Gr00tHead  # noqa: E402
from plug_vla.heads.oft import OFTHead  # noqa: E402

SYNC_COUNTED = (
    "static",
    "static-graph",
    "compile-static-graph",
)  # host syncs counted for these too (eager always)
COMPILE: dict[str, Any] = {"backend": "inductor", "lm_mode": "default"}  # set from the command line
HBM_BW = 3.35e12  # bytes/s, H100 SXM5 HBM3 (datasheet)
BF16_PEAK = 989e12  # FLOP/s, H100 SXM5 dense bf16 (datasheet)
INSTRUCTION = "pick up the black bowl and place it on the plate"
# every eager number first (a failed graph capture cannot cost them), then graphs, then compiles
DEFAULT_PLAN = "a:eager,b:eager,c2b:eager,c8b:eager,a:graph,c2b:graph,c8b:graph,a:compile-lm,c2b:compile"
# seconds an eager / graph item takes on an H100 beyond its build (for the budget check); a compile
# item is budgeted at --item-timeout-s, after which it is aborted
ITEM_COST = {"oft": 15.0, "fast": 60.0, "gr00t": 15.0}
PUBLISHED = {
    "a": "OpenVLA-OFT (7B, parallel decoding, 2 cams + state): 72.9 ms per 8-step chunk on an A100 (published, not measured here)",
    "c2b": "GR00T N1.7: 29.6 ms with TensorRT on an H100 (published, not measured here)",
}


# ---------------------------------------------------------------------------------------------
# Cases
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    key: str
    title: str
    backbone: dict[str, Any]
    head: str  # oft | fast | gr00t
    head_cfg: dict[str, Any]


def cases(tiny: bool) -> dict[str, Case]:
    if tiny:  # the same classes at test size; vocab 1024 so the tiny FAST ids fit past the reserved tail
        q8 = {
            "preset": "tiny",
            "image_size": 16,
            "dtype": "float32",
            "config": {"text_config": {"vocab_size": 1024}},
            "lm_reserved_tail": 128,
        }
        q2 = {"preset": "tiny", "image_size": 16, "dtype": "float32", "layers": 1}
        oft, fast, gr = {"preset": "tiny", "horizon": 8}, {"preset": "tiny", "horizon": 8}, {"preset": "tiny"}
        q8_12 = dict(q2)
    else:
        q8 = {"preset": "qwen3-vl-8b-instruct", "image_size": 224, "dtype": "bfloat16"}
        q2 = {"preset": "qwen3-vl-2b-instruct", "image_size": 224, "dtype": "bfloat16", "layers": 12}
        q8_12 = {**q8, "layers": 12}
        oft = {"preset": "base", "horizon": 8}
        fast = {"preset": "pi0_fast", "horizon": 10}
        gr = {"preset": "n1_7", "num_steps": 4}
    return {
        "a": Case("a", "Qwen3-VL-8B + oft, 2x224 px, H=8, D=7", q8, "oft", oft),
        "b": Case("b", "Qwen3-VL-8B + fast (VLM decode, KV cache), H=10, D=7", q8, "fast", fast),
        "c2b": Case(
            "c2b", "gr00t N1.7 head on Qwen3-VL-2B layer 12 (16 top layers dropped)", q2, "gr00t", gr
        ),
        "c8b": Case(
            "c8b", "gr00t N1.7 head on Qwen3-VL-8B layer 12 (24 top layers dropped)", q8_12, "gr00t", gr
        ),
    }


class ForcedLengthFast(FastHead):
    """Bench only: EOS is never allowed, so every chunk decodes exactly ``max_tokens`` tokens
    (random weights would otherwise stop at an arbitrary length)."""

    last_lengths: list[int] = []

    def _allowed(self, device: torch.device) -> Tensor:
        ok = super()._allowed(device)
        ok[self.eos] = False
        return ok

    def generate(self, features: Features, obs: Observation) -> list[list[int]]:
        seqs = super().generate(features, obs)
        self.last_lengths = [len(s) for s in seqs]
        return seqs


HEADS = {"oft": OFTHead, "fast": ForcedLengthFast, "gr00t": Gr00tHead}


def unit_stats(emb: LiberoFranka) -> dict[str, dict[str, list[float]]]:
    """Model-space stats (mean 0, std 1, range [-1, 1]) for every normalized key: the numbers do
    not change the work done per call."""
    out = {}
    for group, keys in (("state", emb.state_keys()), ("action", emb.action_keys())):
        for vk in keys:
            d = vk.model_dim
            out[vk.stats_tag(group)] = {
                "mean": [0.0] * d,
                "std": [1.0] * d,
                "min": [-1.0] * d,
                "max": [1.0] * d,
                "q01": [-1.0] * d,
                "q99": [1.0] * d,
            }
    return out


def make_embodiment(host_px: int) -> LiberoFranka:
    shapes = {} if host_px == 256 else {n: [3, host_px, host_px] for n in ("image", "wrist_image")}
    emb = LiberoFranka(LiberoFrankaConfig(image_shapes=shapes))
    emb.set_stats(unit_stats(emb))
    return emb


def clear_hf_init_flags(model: nn.Module) -> None:
    for m in model.modules():
        m.__dict__.pop("_is_hf_initialized", None)
    for t in [*model.parameters(), *model.buffers()]:
        t.__dict__.pop("_is_hf_initialized", None)


def build_backbone(cfg: dict[str, Any], emb: LiberoFranka, device: torch.device, how: str) -> Qwen3VLBackbone:
    """Our Qwen3VLBackbone. ``meta``: modules on the meta device, then ``to_empty`` on ``device`` and
    transformers' own initialisation there (weights, RoPE buffers, tying); ``cuda``/``cpu``: direct."""
    bcfg = bind(Qwen3VLBackbone.Config, cfg, where="backbone")
    if how == "meta":
        with torch.device("meta"):
            bb = Qwen3VLBackbone(bcfg, emb.schema)
        bb.to_empty(device=device)
        clear_hf_init_flags(bb.vlm)
        with torch.no_grad():
            bb.vlm.init_weights()  # normal(0, initializer_range), norms 1, RoPE inv_freq recomputed, ties
    else:
        with torch.device(device):
            bb = Qwen3VLBackbone(bcfg, emb.schema)
    return bb.eval()


def build_head(
    case: Case,
    bb: Qwen3VLBackbone,
    emb: LiberoFranka,
    device: torch.device,
    dtype: torch.dtype,
    fast_tokens: int | None = None,
) -> nn.Module:
    cls = HEADS[case.head]
    hc = dict(case.head_cfg)
    if case.head == "fast" and fast_tokens is not None:
        hc["max_tokens"] = fast_tokens
    hcfg = bind(cls.Config, hc, where="head")
    spec = head_spec(bb, emb.schema, num_embodiments=int(getattr(hcfg, "num_embodiments", 1) or 1))
    with torch.device(device):
        head = cls(hcfg, spec)
    if case.head == "fast":  # fit the BPE on smooth synthetic chunks (the decoder needs a fitted vocabulary)
        g = torch.Generator().manual_seed(0)
        h, d = hcfg.horizon, spec.action_dim
        walk = torch.cumsum(torch.randn(512, h, d, generator=g) * 0.15, dim=1)
        head.fit((walk / walk.abs().amax().clamp_min(1e-6)).clamp(-1, 1))
    head.to(dtype)
    check_shapes(emb.schema, bb, head)
    return head.eval()


# ---------------------------------------------------------------------------------------------
# CUDA graphs and torch.compile around the heads' inner networks
# ---------------------------------------------------------------------------------------------
@dataclass
class _Entry:
    spec: Any
    static: list[Any]
    src: list[tuple[Tensor, int] | None]
    graph: Any = None
    out: Any = None


class GraphedCall:
    """One CUDA graph per input signature of ``fn``; each call copies its tensors into the static
    inputs and replays. A tensor that is the same object at the same version as the one copied
    last time is not copied again (GR00T's cached K/V, reused by all 4 steps). ``capture=False``
    runs ``fn`` on the static inputs instead of replaying a graph: the same plumbing on a CPU."""

    def __init__(self, fn: Callable[..., Any], capture: bool = True, warmup: int = 2) -> None:
        self.fn, self.capture, self.warmup = fn, capture, warmup
        self.entries: dict[Any, _Entry] = {}

    @staticmethod
    def _sig(leaves: list[Any], spec: Any) -> Any:
        return (str(spec),) + tuple(
            (tuple(x.shape), x.dtype, str(x.device)) if isinstance(x, Tensor) else repr(x) for x in leaves
        )

    def _load(self, e: _Entry, leaves: list[Any]) -> None:
        for i, x in enumerate(leaves):
            if not isinstance(x, Tensor):
                continue
            last = e.src[i]
            if last is not None and last[0] is x and last[1] == x._version:
                continue
            e.static[i].copy_(x)
            e.src[i] = (x, x._version)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        leaves, spec = tree_flatten((args, kwargs))
        sig = self._sig(leaves, spec)
        e = self.entries.get(sig)
        if e is None:
            static = [x.clone() if isinstance(x, Tensor) else x for x in leaves]
            e = _Entry(spec, static, [None] * len(leaves))
            self._load(e, leaves)
            a, k = tree_unflatten(static, spec)
            if self.capture:
                s = torch.cuda.Stream()
                s.wait_stream(torch.cuda.current_stream())
                with torch.cuda.stream(s):
                    for _ in range(self.warmup):
                        self.fn(*a, **k)
                torch.cuda.current_stream().wait_stream(s)
                e.graph = torch.cuda.CUDAGraph()
                with torch.cuda.graph(e.graph):
                    e.out = self.fn(*a, **k)
            self.entries[sig] = e
        else:
            self._load(e, leaves)
        if self.capture:
            e.graph.replay()
            out = e.out
        else:
            a, k = tree_unflatten(e.static, e.spec)
            out = self.fn(*a, **k)
        return tree_map(lambda t: t.clone() if isinstance(t, Tensor) else t, out)


def _cloning(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Outputs of a cudagraph-tree replay are overwritten by the next replay: hand out copies."""

    def call(*a: Any, **k: Any) -> Any:
        return tree_map(lambda t: t.clone() if isinstance(t, Tensor) else t, fn(*a, **k))

    return call


def wrap_head(head: nn.Module, variant: str, device: torch.device) -> Callable[[], None]:
    """Route the head's inner network through a CUDA graph or torch.compile; returns the undo."""
    if variant == "eager":
        return lambda: None
    if variant in ("graph", "compile-lm", "static-graph", "compile-static-graph"):
        wrap: Callable[[Callable[..., Any]], Callable[..., Any]] = lambda f: GraphedCall(  # noqa: E731
            f, capture=device.type == "cuda"
        )
    else:  # compile
        kw = {"mode": "reduce-overhead"} if COMPILE["backend"] == "inductor" else {}
        wrap = lambda f: _cloning(torch.compile(f, backend=COMPILE["backend"], dynamic=False, **kw))  # noqa: E731
    if isinstance(head, OFTHead):

        def inner(tokens: Tensor, mask: Tensor, state: Tensor, emb: Tensor | None) -> Tensor:
            obs = Observation(images={}, image_masks={}, state=state, instruction=("",), embodiment_id=emb)
            return OFTHead.predict(head, Features(tokens=tokens, mask=mask), obs)

        fn = wrap(inner)
        head.predict = lambda f, o: fn(f.tokens, f.mask, o.state, o.embodiment_id)  # type: ignore[method-assign]
        return lambda: head.__dict__.pop("predict", None)
    if isinstance(head, Gr00tHead):
        head.velocity = wrap(head.velocity)  # type: ignore[method-assign]
        return lambda: head.__dict__.pop("velocity", None)
    raise ValueError(f"no {variant} variant for {type(head).__name__}")


def static_prefix(
    bb: Qwen3VLBackbone, head: nn.Module, graphs: bool, device: torch.device
) -> Callable[[], None]:
    """Route ``encode`` through the backbone's static-shape path (cached instruction-only inputs,
    sync-free vision tower with batched per-image attention, index writes instead of boolean masks);
    ``graphs``: its vision tower and LLM prefix each replayed as one CUDA graph (plain calls of the
    same static-buffer plumbing on a CPU). Returns the undo."""
    if not bb.static_applies():
        raise ValueError("the static prefix path does not apply to this backbone configuration")
    if graphs and head.wants_layer_kv:
        raise ValueError("static-graph: the recorded layer K/V would be capture-time buffers")
    bb.static_prefix = True
    if graphs:
        cap = device.type == "cuda"
        bb.vision_static = GraphedCall(bb.vision_static, capture=cap)  # type: ignore[method-assign]
        bb.lm_static = GraphedCall(bb.lm_static, capture=cap)  # type: ignore[method-assign]

    def undo() -> None:
        bb.static_prefix = False
        bb.__dict__.pop("vision_static", None)
        bb.__dict__.pop("lm_static", None)

    return undo


def _lm_mode() -> dict[str, str]:
    """``--lm-compile-mode`` as torch.compile's ``mode`` (inductor only)."""
    return {"mode": COMPILE["lm_mode"]} if COMPILE["backend"] == "inductor" else {}


def compile_vision(bb: Qwen3VLBackbone) -> Callable[[], None]:
    """torch.compile the static-path vision tower as one graph (its blocks unrolled: the elementwise
    work between the matmuls fused); a later ``static_prefix(graphs=True)`` captures the result."""
    bb.vision_static = torch.compile(
        bb.vision_static, backend=COMPILE["backend"], dynamic=False, **_lm_mode()
    )  # type: ignore[method-assign]
    return lambda: bb.__dict__.pop("vision_static", None)


def compile_lm(bb: Qwen3VLBackbone, head: nn.Module) -> Callable[[], None]:
    """torch.compile every LM decoder layer; attention back on plain SDPA (no K/V recording)."""
    if head.wants_layer_kv:
        raise ValueError("compile-lm bypasses the K/V recorder, which this head reads")
    lm = bb.language_model
    cfgs = {id(c): c for c in [lm.config, *(layer.self_attn.config for layer in lm.layers)]}
    saved = {k: c._attn_implementation for k, c in cfgs.items()}
    for c in cfgs.values():
        c._attn_implementation = bb.config.attn_implementation
    for layer in lm.layers:
        layer.compile(backend=COMPILE["backend"], dynamic=False, **_lm_mode())

    def undo() -> None:
        for layer in lm.layers:
            layer._compiled_call_impl = None
        for k, c in cfgs.items():
            c._attn_implementation = saved[k]

    return undo


# ---------------------------------------------------------------------------------------------
# Timing
# ---------------------------------------------------------------------------------------------
class Probe:
    """Marks the stage boundaries of one ``predict_action`` call: CUDA events on a GPU (no extra
    synchronisation), host clocks on a CPU."""

    STAGES = (
        ("pre", "start", "vision0"),
        ("vision", "vision0", "vision1"),
        ("prefix", "vision1", "prefix1"),
        ("head", "prefix1", "head1"),
    )

    def __init__(self, policy: VLAPolicy, device: torch.device) -> None:
        self.cuda = device.type == "cuda"
        self.policy = policy
        self.marks: dict[str, Any] = {}
        bb = policy.backbone
        vis = bb.vlm.model.visual
        self.handles = [
            vis.register_forward_pre_hook(lambda m, a: self.mark("vision0")),
            vis.register_forward_hook(lambda m, a, o: self.mark("vision1")),
        ]
        encode, sample = policy.backbone.encode, policy.head.sample
        # the static path calls ``vision_static`` (maybe a graph replay) instead of the tower's forward
        self._vision_static = bb.__dict__.get("vision_static")
        vision_static = bb.vision_static

        def vision_probe(*a: Any, **kw: Any) -> Any:
            self.mark("vision0")
            out = vision_static(*a, **kw)
            self.mark("vision1")
            return out

        bb.vision_static = vision_probe  # type: ignore[method-assign]

        def encode_probe(obs: Observation, **kw: Any) -> Features:
            out = encode(obs, **kw)
            self.mark("prefix1")
            return out

        def sample_probe(features: Features, obs: Observation, **kw: Any) -> Any:
            out = sample(features, obs, **kw)
            self.mark("head1")
            return out

        policy.backbone.encode = encode_probe  # type: ignore[method-assign]
        policy.head.sample = sample_probe  # type: ignore[method-assign]

    def mark(self, name: str) -> None:
        if self.cuda:
            ev = torch.cuda.Event(enable_timing=True)
            ev.record()
            self.marks[name] = ev
        else:
            self.marks[name] = time.perf_counter()

    def ms(self, a: str, b: str) -> float:
        if self.cuda:
            return float(self.marks[a].elapsed_time(self.marks[b]))
        return (self.marks[b] - self.marks[a]) * 1e3

    def call(self, raw: dict[str, Any], instruction: str) -> tuple[np.ndarray, dict[str, float]]:
        self.marks.clear()
        t0 = time.perf_counter()
        self.mark("start")
        actions = self.policy.predict_action(raw, instruction)  # numpy on the host: synchronised
        total = (time.perf_counter() - t0) * 1e3
        if self.cuda:
            torch.cuda.synchronize()
        parts = {name: self.ms(a, b) for name, a, b in self.STAGES}
        parts["post"] = max(0.0, total - self.ms("start", "head1"))
        parts["total"] = total
        return actions, parts

    def remove(self) -> None:
        for h in self.handles:
            h.remove()
        bb = self.policy.backbone
        bb.__dict__.pop("encode", None)
        if self._vision_static is None:
            bb.__dict__.pop("vision_static", None)
        else:
            bb.vision_static = self._vision_static  # type: ignore[method-assign]
        self.policy.head.__dict__.pop("sample", None)


def summarize(rows: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    out = {}
    for k in rows[0]:
        a = np.asarray([r[k] for r in rows])
        out[k] = {
            "p50": float(np.percentile(a, 50)),
            "p99": float(np.percentile(a, 99)),
            "mean": float(a.mean()),
            "min": float(a.min()),
        }
    return out


def count_syncs(fn: Callable[[], Any]) -> dict[str, Any]:
    """Host<->device synchronisations in one call (torch's sync debug mode), grouped by call site."""
    sites: Counter[str] = Counter()
    old = warnings.showwarning

    def show(
        message: Any, category: Any, filename: str, lineno: int, file: Any = None, line: Any = None
    ) -> None:
        if "synchronizing" not in str(message):
            return
        frames = [f for f in traceback.extract_stack()[:-1] if "/torch/" not in f.filename]
        f = frames[-1] if frames else None
        sites[f"{Path(f.filename).name}:{f.lineno}" if f else "?"] += 1

    torch.cuda.synchronize()
    if not hasattr(torch.cuda, "set_sync_debug_mode"):
        return {"count": -1, "sites": {}}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            warnings.showwarning = show
            torch.cuda.set_sync_debug_mode("warn")
            try:
                fn()
            finally:
                torch.cuda.set_sync_debug_mode("default")
                warnings.showwarning = old
    except Exception as e:  # noqa: BLE001 - a counter problem must not cost the item its timings
        return {"count": -1, "sites": {}, "error": f"{type(e).__name__}: {str(e)[:200]}"}
    return {"count": sum(sites.values()), "sites": dict(sites.most_common(12))}


def gqa_sdpa_flop(
    query_shape: tuple[int, ...],
    key_shape: tuple[int, ...],
    value_shape: tuple[int, ...],
    *args: Any,
    **kw: Any,
) -> int:
    """FLOPs of one attention forward, (B, H, S, D) layout, heads taken from the query.

    torch's own formula asserts that query, key and value have the same head count, which grouped-
    query attention (``enable_gqa``: 32 query and 8 K/V heads in Qwen3-VL-8B's LLM) breaks; each
    query head still does a full ``S_q x S_k`` product against its (shared) K/V head."""
    b, h, s_q, d_q = query_shape
    s_k, d_v = key_shape[-2], value_shape[-1]
    return 2 * b * h * s_q * s_k * d_q + 2 * b * h * s_q * s_k * d_v


def sdpa_flop_mapping() -> dict[Any, Callable[..., int]]:
    """FlopCounterMode ``custom_mapping``: every forward SDPA kernel counted with ``gqa_sdpa_flop``
    (CUDA: flash / efficient / cudnn; CPU: flash_for_cpu, which torch does not count at all)."""
    aten = torch.ops.aten
    names = (
        "_scaled_dot_product_flash_attention",
        "_scaled_dot_product_efficient_attention",
        "_scaled_dot_product_cudnn_attention",
        "_scaled_dot_product_flash_attention_for_cpu",
    )
    return {getattr(aten, n): gqa_sdpa_flop for n in names if hasattr(aten, n)}


def count_flops(fn: Callable[[], Any]) -> float:
    """FLOPs of one call (``torch.utils.flop_counter``, GQA-aware attention); nan if counting fails,
    so a counter problem never costs an item its timings."""
    from torch.utils.flop_counter import FlopCounterMode

    try:
        with FlopCounterMode(display=False, custom_mapping=sdpa_flop_mapping()) as fc:
            fn()
        return float(fc.get_total_flops())
    except Exception as e:  # noqa: BLE001 - reported, not raised
        print(f"  [flops] counting failed: {type(e).__name__}: {str(e)[:200]}", flush=True)
        return float("nan")


def profile_calls(fn: Callable[[], Any], device: torch.device, out: str | None, tag: str) -> str:
    """torch.profiler over 3 calls: the ops by host time and by device time, written to
    ``profile_<tag>.txt`` under ``out`` (where the host time of ``pre`` goes); returns the path or
    an error string (profiling never fails an item)."""
    from torch.profiler import ProfilerActivity, profile

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    try:
        with profile(activities=acts, record_shapes=False) as prof:
            for _ in range(3):
                fn()
        ka = prof.key_averages()
        text = "by self host time (3 calls)\n" + ka.table(sort_by="self_cpu_time_total", row_limit=40)
        if device.type == "cuda":
            text += "\nby device time (3 calls)\n" + ka.table(sort_by="self_device_time_total", row_limit=25)
        if not out:
            return "no --out"
        path = Path(out) / f"profile_{tag}.txt"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        trace = path.with_suffix(".trace.json")
        prof.export_chrome_trace(str(trace))  # chrome://tracing / perfetto: host gaps between launches
        import gzip

        (trace.parent / (trace.name + ".gz")).write_bytes(gzip.compress(trace.read_bytes()))
        trace.unlink()
        return str(path)
    except Exception as e:  # noqa: BLE001 - reported, not raised
        return f"error: {type(e).__name__}: {str(e)[:200]}"


def param_bytes(params: Iterator[nn.Parameter] | list[nn.Parameter]) -> int:
    return sum(p.numel() * p.element_size() for p in params)


def bytes_per_chunk(policy: VLAPolicy, prefix_len: int, fast_tokens: int = 0) -> dict[str, float]:
    """Weight bytes one chunk must read at batch 1 (each weight once per pass that uses it)."""
    bb, head = policy.backbone, policy.head
    lm = bb.language_model
    emb_row = lm.embed_tokens.weight[0].numel() * lm.embed_tokens.weight.element_size()
    out = {
        "vision": param_bytes(list(bb.vlm.model.visual.parameters())),
        "lm": param_bytes(list(lm.layers.parameters()) + list(lm.norm.parameters())) + prefix_len * emb_row,
    }
    if isinstance(head, Gr00tHead):  # cross-attention K/V, feature norm and state token: once per chunk
        once_mods = [head.vlln, head.state_encoder, *(blk.kv for blk in head.blocks if blk.cross)]
        once_ids = {id(p) for m in once_mods for p in m.parameters()}
        once, per_step = 0, 0
        for m in head.modules():
            for p in m.parameters(recurse=False):
                b = p.numel() * p.element_size()
                if isinstance(m, CategoryLinear):
                    b //= m.weight.shape[0]  # one embodiment's slot of the bank is read
                if id(p) in once_ids:
                    once += b
                else:
                    per_step += b
        out["head"] = once + head.config.num_steps * per_step
    elif isinstance(head, FastHead):
        step = out["lm"] - prefix_len * emb_row + param_bytes(list(bb.lm_head.parameters())) + emb_row
        out["head"] = fast_tokens * step + param_bytes(list(head.parameters()))
    else:
        out["head"] = param_bytes(list(head.parameters()))
    out["total"] = sum(out.values())
    return out


def ceilings(device: torch.device) -> dict[str, float]:
    """Copy bandwidth (bytes read + written) and bf16 matmul rate on this card, random data."""
    n = 1 << 30
    x = torch.randn(n // 2, device=device, dtype=torch.bfloat16)
    y = torch.empty_like(x)
    a = torch.randn(8192, 8192, device=device, dtype=torch.bfloat16)
    b = torch.randn(8192, 8192, device=device, dtype=torch.bfloat16)

    def timed(f: Callable[[], Any], reps: int) -> float:
        for _ in range(3):
            f()
        s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        s.record()
        for _ in range(reps):
            f()
        e.record()
        torch.cuda.synchronize()
        return s.elapsed_time(e) / 1e3 / reps

    copy_s = timed(lambda: y.copy_(x), 20)
    mm_s = timed(lambda: a @ b, 20)
    return {"copy_bytes_per_s": 2 * n / copy_s, "bf16_flops_per_s": 2 * 8192**3 / mm_s}


# ---------------------------------------------------------------------------------------------
# Running the plan
# ---------------------------------------------------------------------------------------------
@dataclass
class Runner:
    args: argparse.Namespace
    device: torch.device
    dtype: torch.dtype
    cases: dict[str, Case]
    t0: float = field(default_factory=time.time)
    results: dict[str, Any] = field(default_factory=dict)
    backbones: dict[str, Qwen3VLBackbone] = field(default_factory=dict)
    eager_actions: dict[str, np.ndarray] = field(default_factory=dict)
    eager_flops: dict[str, float] = field(default_factory=dict)

    def elapsed(self) -> float:
        return time.time() - self.t0

    def save(self) -> None:
        if self.args.out:
            path = Path(self.args.out) / "infer_8b.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(self.results, indent=1, default=str))

    def backbone(self, case: Case, emb: LiberoFranka) -> Qwen3VLBackbone:
        key = json.dumps(case.backbone, sort_keys=True)
        if key not in self.backbones:
            torch.manual_seed(0)
            t = time.time()
            self.backbones[key] = build_backbone(case.backbone, emb, self.device, self.args.build)
            bb = self.backbones[key]
            print(
                f"  built {case.backbone.get('preset')} layers={len(bb.language_model.layers)} "
                f"({sum(p.numel() for p in bb.parameters()) / 1e9:.3f}B params, {self.args.build}) "
                f"in {time.time() - t:.1f} s",
                flush=True,
            )
        return self.backbones[key]

    def release(self, keep: set[str]) -> None:
        for key in list(self.backbones):
            if key not in keep:
                del self.backbones[key]
        gc.collect()
        if self.device.type == "cuda":
            torch.cuda.empty_cache()

    def raw_obs(self) -> dict[str, Any]:
        rng = np.random.default_rng(0)
        px = self.args.host_px
        return {
            "observation.images.image": rng.integers(0, 256, (px, px, 3), dtype=np.uint8),
            "observation.images.wrist_image": rng.integers(0, 256, (px, px, 3), dtype=np.uint8),
            "observation.state": rng.standard_normal(8).astype(np.float32),
        }

    def run_item(self, case: Case, variant: str) -> list[dict[str, Any]]:
        a = self.args
        emb = make_embodiment(a.host_px)
        bb = self.backbone(case, emb)
        lengths = [int(x) for x in a.fast_tokens.split(",")] if case.head == "fast" else [None]
        out = []
        for n_tok in lengths:
            torch.manual_seed(1)
            head = build_head(case, bb, emb, self.device, self.dtype, n_tok)
            policy = VLAPolicy(bb, head, emb).to(self.device).eval()
            policy.requires_grad_(False)  # inference only (also keeps FlopCounterMode's module tracker quiet)
            undo = [wrap_head(head, variant, self.device)] if variant not in ("eager", "static") else []
            if variant in ("compile-lm", "compile-static-graph"):
                undo.append(compile_lm(bb, head))
            if variant == "compile-static-graph":
                undo.append(compile_vision(bb))
            if variant in ("static", "static-graph", "compile-static-graph"):
                undo.append(static_prefix(bb, head, variant != "static", self.device))
            probe = Probe(policy, self.device)
            raw = self.raw_obs()
            try:
                out.append(self._measure(case, variant, policy, probe, raw, n_tok))
            finally:
                probe.remove()
                for u in undo:
                    u()
                del policy, head
        return out

    def _measure(
        self,
        case: Case,
        variant: str,
        policy: VLAPolicy,
        probe: Probe,
        raw: dict[str, Any],
        n_tok: int | None,
    ) -> dict[str, Any]:
        a = self.args
        fast = case.head == "fast"
        warm, n = (a.fast_warmup, a.fast_n) if fast else (a.warmup, a.n)
        from torch._dynamo.utils import counters

        counters.clear()
        t = time.time()
        torch.manual_seed(123)
        first, _ = probe.call(raw, INSTRUCTION)  # compile / capture happen here
        first_s = time.time() - t
        for _ in range(warm):
            probe.call(raw, INSTRUCTION)
        # same noise as the eager run of this case: a graph or compile must give the same chunk
        torch.manual_seed(123)
        check, _ = probe.call(raw, INSTRUCTION)
        rows = [probe.call(raw, INSTRUCTION)[1] for _ in range(n)]
        key = f"{case.key}/{n_tok}"
        if variant == "eager":
            self.eager_actions[key] = check
        ref = self.eager_actions.get(key)
        bb = policy.backbone
        prefix_len = len(bb.token_ids(INSTRUCTION))
        item: dict[str, Any] = {
            "case": case.key,
            "title": case.title,
            "variant": variant,
            "n": n,
            "warmup": warm,
            "first_call_s": round(first_s, 2),
            "prefix_tokens": prefix_len,
            "image_tokens": bb.tokens_per_camera * len(bb.schema.cameras),
            "actions_shape": list(check.shape),
            "actions_finite": bool(np.isfinite(check).all()),
            "ms": summarize(rows),
        }
        if ref is not None and variant != "eager":
            item["max_abs_diff_vs_eager"] = float(np.abs(check - ref).max())
        if variant.startswith("compile"):
            item["dynamo"] = {
                "unique_graphs": int(counters["stats"].get("unique_graphs", 0)),
                "graph_breaks": int(sum(counters["graph_break"].values())),
                "break_reasons": [r[:160] for r in list(counters["graph_break"])[:5]],
            }
        if fast:
            item["fast_tokens"] = n_tok
            item["generated_tokens"] = list(policy.head.last_lengths)
        item["bytes"] = bytes_per_chunk(policy, prefix_len, n_tok or 0)
        if variant == "eager":
            self.eager_flops[key] = count_flops(lambda: probe.call(raw, INSTRUCTION))
        if self.device.type == "cuda" and (variant == "eager" or variant in SYNC_COUNTED):
            item["syncs"] = count_syncs(lambda: probe.call(raw, INSTRUCTION))
        if key in self.eager_flops:  # the same work in every variant: counted once, on the eager run
            item["flops"] = self.eager_flops[key]
        if f"{case.key}:{variant}" in {p for p in (a.profile or "").split(",") if p}:
            item["profile"] = profile_calls(
                lambda: probe.call(raw, INSTRUCTION), self.device, a.out, f"{case.key}_{variant}"
            )
        return item

    def floors(self, item: dict[str, Any]) -> dict[str, float]:
        ceil = self.results.get("ceilings") or {}
        f = {"bw_ms": item["bytes"]["total"] / HBM_BW * 1e3}
        if "flops" in item and not np.isfinite(item["flops"]):
            item.pop("flops")
        if "flops" in item:
            f["flop_ms"] = item["flops"] / BF16_PEAK * 1e3
        if ceil:
            f["bw_ms_measured"] = item["bytes"]["total"] / ceil["copy_bytes_per_s"] * 1e3
            if "flops" in item:
                f["flop_ms_measured"] = item["flops"] / ceil["bf16_flops_per_s"] * 1e3
        f["floor_ms"] = max(f["bw_ms"], f.get("flop_ms", 0.0))
        return f

    def run(self, plan: list[tuple[str, str]]) -> None:
        a = self.args
        self.results["items"] = []
        self.results["skipped"] = []
        for i, (ck, variant) in enumerate(plan):
            case = self.cases[ck]
            compiles = variant.startswith("compile")
            est = (
                a.item_timeout_s if compiles else ITEM_COST[case.head] + (5.0 if "graph" in variant else 0.0)
            )
            if a.budget_s and self.elapsed() + est > a.budget_s:
                print(
                    f"[skip] {ck}:{variant}: {self.elapsed():.0f} s used, ~{est:.0f} s more would pass "
                    f"--budget-s {a.budget_s}",
                    flush=True,
                )
                self.results["skipped"].append(f"{ck}:{variant} (budget)")
                continue
            print(f"[{self.elapsed():6.1f} s] {ck}:{variant}  {case.title}", flush=True)
            try:
                with item_timeout(a.item_timeout_s if compiles else 0):
                    items = self.run_item(case, variant)
            except Exception as e:  # one variant failing (compile on a new stack) must not end the run
                msg = "".join(traceback.format_exception_only(type(e), e)).strip()
                print(f"  FAILED {ck}:{variant}: {msg[:400]}", flush=True)
                traceback.print_exc(limit=-8)
                self.results["skipped"].append(f"{ck}:{variant} (failed: {msg[:200]})")
                torch._dynamo.reset()
                continue
            finally:
                keep = {json.dumps(self.cases[c].backbone, sort_keys=True) for c, _ in plan[i + 1 :]}
                self.release(keep)
            for it in items:
                it["floors"] = self.floors(it)
                self.results["items"].append(it)
                print("  " + row(it), flush=True)
            self.save()


@contextlib.contextmanager
def item_timeout(seconds: float) -> Iterator[None]:
    """Abort one plan item that runs too long (a compile that does not finish)."""
    if not seconds or not hasattr(signal, "SIGALRM"):
        yield
        return

    def fire(signum: int, frame: Any) -> None:
        raise TimeoutError(f"item ran past --item-timeout-s {seconds:.0f}")

    old = signal.signal(signal.SIGALRM, fire)
    signal.alarm(int(seconds))
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def row(it: dict[str, Any]) -> str:
    m, f = it["ms"], it.get("floors", {})
    s = (
        f"{it['case']:<4} {it['variant']:<10} n={it['n']:<4} total p50 {m['total']['p50']:8.2f}  p99 "
        f"{m['total']['p99']:8.2f} ms | pre {m['pre']['p50']:6.2f} vision {m['vision']['p50']:6.2f} prefix "
        f"{m['prefix']['p50']:7.2f} head {m['head']['p50']:7.2f} post {m['post']['p50']:5.2f}"
    )
    if f:
        s += f" | floor {f['floor_ms']:.2f} ms (bw {f['bw_ms']:.2f}"
        s += f", flop {f['flop_ms']:.2f})" if "flop_ms" in f else ")"
        s += f" gap x{m['total']['p50'] / f['floor_ms']:.1f}"
    if "fast_tokens" in it:
        n = it["fast_tokens"]
        per = m["head"]["p50"] / n
        s += f" | {n} tok: {per:.2f} ms/tok, {1e3 / per:.0f} tok/s"
    if "max_abs_diff_vs_eager" in it:
        s += f" | diff vs eager {it['max_abs_diff_vs_eager']:.2e}"
    if "syncs" in it:
        s += f" | {it['syncs']['count']} host syncs"
    return s


def report(results: dict[str, Any]) -> str:
    """The closing table, rows as bench/README.md takes them."""
    lines = [
        "",
        "case | variant | n | total p50 / p99 ms | pre | vision | prefix | head | post | floor ms (bw, flop) | gap",
    ]
    for it in results.get("items", []):
        m, f = it["ms"], it["floors"]
        label = it["case"] + (f"/{it['fast_tokens']} tokens" if "fast_tokens" in it else "")
        lines.append(
            f"{label} | {it['variant']} | {it['n']} | {m['total']['p50']:.2f} / {m['total']['p99']:.2f} | "
            f"{m['pre']['p50']:.2f} | {m['vision']['p50']:.2f} | {m['prefix']['p50']:.2f} | {m['head']['p50']:.2f} | "
            f"{m['post']['p50']:.2f} | {f['floor_ms']:.2f} ({f['bw_ms']:.2f}, {f.get('flop_ms', float('nan')):.2f}) | "
            f"x{m['total']['p50'] / f['floor_ms']:.1f}"
        )
    fast = [it for it in results.get("items", []) if "fast_tokens" in it]
    if fast:
        lines.append("")
        lines.append("FAST (b): tokens | ms/token | tokens/s | chunk p50 ms | a 1 s chunk needs 30-60 tokens")
        for it in fast:
            n, h = it["fast_tokens"], it["ms"]["head"]["p50"]
            lines.append(
                f"  {n} | {h / n:.2f} | {1e3 * n / h:.0f} | {it['ms']['total']['p50']:.1f} | "
                f"{'real time' if it['ms']['total']['p50'] < 1000 else 'slower than real time'} "
                f"for 1 s chunks"
            )
    syncs = [it for it in results.get("items", []) if it.get("syncs")]
    if syncs:
        lines.append("")
        lines.append("host<->device synchronisations per call (eager), top call sites:")
        for it in syncs:
            top = ", ".join(f"{k} x{v}" for k, v in list(it["syncs"]["sites"].items())[:6])
            lines.append(
                f"  {it['case']}{'/' + str(it['fast_tokens']) if 'fast_tokens' in it else ''}: "
                f"{it['syncs']['count']}: {top}"
            )
    oft = [it for it in results.get("items", []) if it["case"] == "a"]
    if oft:
        best = min(oft, key=lambda it: it["ms"]["total"]["p50"])
        p50 = best["ms"]["total"]["p50"]
        lines.append(
            f"(a) target 20 ms p50: best {p50:.2f} ms ({best['variant']}), "
            f"{'met' if p50 <= 20 else 'not met'}; floor {best['floors']['floor_ms']:.2f} ms"
        )
    for k, v in PUBLISHED.items():
        lines.append(f"published ({k}): {v}")
    if results.get("skipped"):
        lines.append("skipped: " + "; ".join(results["skipped"]))
    return "\n".join(lines)


def meta_summary(
    tiny: bool = False, keys: tuple[str, ...] = ("a", "b", "c2b", "c8b")
) -> dict[str, dict[str, Any]]:
    """Full-size cases built on the meta device (no memory): parameters and the weight-bytes floor."""
    out = {}
    emb = make_embodiment(256)
    meta = torch.device("meta")
    for key in keys:
        case = cases(tiny)[key]
        n_tok = 30 if case.head == "fast" else None
        with meta:
            bb = Qwen3VLBackbone(bind(Qwen3VLBackbone.Config, case.backbone, where="backbone"), emb.schema)
        head = build_head(case, bb, emb, meta, torch.bfloat16, n_tok)
        n = len(bb.token_ids(INSTRUCTION))
        by = bytes_per_chunk(VLAPolicy(bb, head, emb), n, n_tok or 0)
        out[key] = {
            "backbone_params": sum(p.numel() for p in bb.parameters()),
            "lm_layers": len(bb.language_model.layers),
            "head_params": sum(p.numel() for p in head.parameters()),
            "prefix_tokens": n,
            "bytes": by,
            "bw_floor_ms": by["total"] / HBM_BW * 1e3,
        }
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tiny", action="store_true", help="tiny presets of the same classes (CPU check)")
    ap.add_argument("--device", default=None, help="default: cuda if available, else cpu")
    ap.add_argument("--plan", default=None, help=f"case:variant items (default {DEFAULT_PLAN})")
    ap.add_argument(
        "--build",
        choices=["meta", "cuda", "cpu"],
        default="meta",
        help="meta: modules on meta, then to_empty + init on the device (default)",
    )
    ap.add_argument("--n", type=int, default=200, help="timed calls per item (OFT, GR00T)")
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--fast-n", type=int, default=20, help="timed calls per FAST length")
    ap.add_argument("--fast-warmup", type=int, default=3)
    ap.add_argument("--fast-tokens", default="30,60", help="forced decode lengths for case b")
    ap.add_argument("--host-px", type=int, default=256, help="camera frames as the simulator gives them")
    ap.add_argument("--budget-s", type=float, default=460.0, help="start no item that could end past this")
    ap.add_argument("--item-timeout-s", type=float, default=150.0, help="abort a compile item after this")
    ap.add_argument(
        "--ceilings",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="measure copy bandwidth and matmul rate first (GPU only)",
    )
    ap.add_argument(
        "--compile-backend",
        default="inductor",
        help="torch.compile backend (inductor: mode reduce-overhead for heads; cudagraphs, aot_eager)",
    )
    ap.add_argument(
        "--lm-compile-mode",
        default="default",
        help="inductor mode for the LM layers in compile-lm (default, max-autotune-no-cudagraphs, ...)",
    )
    ap.add_argument(
        "--no-hf-checks",
        action="store_true",
        help="TRANSFORMERS_DISABLE_TORCH_CHECK=1: skip transformers' data-dependent input checks",
    )
    ap.add_argument("--profile", default="", help="case:variant items to profile (3 calls, tables to --out)")
    ap.add_argument("--meta-only", action="store_true", help="full-size cases on meta: sizes and floors only")
    ap.add_argument("--out", default=os.environ.get("OUT"), help="folder for infer_8b.json")
    args = ap.parse_args(argv)

    if args.meta_only:
        summary = meta_summary(args.tiny)
        for k, v in summary.items():
            print(k, {kk: (round(vv, 3) if isinstance(vv, float) else vv) for kk, vv in v.items()})
        return {"meta": summary}

    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if args.tiny:
        torch.set_num_threads(1)  # a shared 2-core CI box: threads only contend
        args.n = min(args.n, 3)
        args.warmup = min(args.warmup, 1)
        args.fast_n = min(args.fast_n, 2)
        args.fast_warmup = min(args.fast_warmup, 1)
        args.host_px = 32 if args.host_px == 256 else args.host_px
        if args.fast_tokens == "30,60":
            args.fast_tokens = "4,8"
        args.plan = args.plan or "a:eager,a:graph,a:static,a:static-graph,b:eager,c2b:eager,c2b:graph"
        args.budget_s = 0.0
    if args.build != "meta" and args.build != device.type:
        args.build = device.type
    plan = [tuple(p.split(":")) for p in (args.plan or DEFAULT_PLAN).split(",") if p]
    COMPILE.update(backend=args.compile_backend, lm_mode=args.lm_compile_mode)
    if args.no_hf_checks:
        os.environ["TRANSFORMERS_DISABLE_TORCH_CHECK"] = "1"
    if device.type != "cuda" and args.compile_backend == "inductor":  # inductor on a CPU needs a toolchain
        plan = [p for p in plan if p[1] in ("eager", "graph", "static", "static-graph")]
    dtype = torch.float32 if args.tiny else torch.bfloat16
    import transformers

    env = {
        "device": torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else platform.processor() or "cpu",
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "transformers_path": str(Path(transformers.__file__).parent),
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "argv": sys.argv,
        "tiny": args.tiny,
        "instruction": INSTRUCTION,
        "hf_checks": os.environ.get("TRANSFORMERS_DISABLE_TORCH_CHECK", "0") != "1",
    }
    print(json.dumps(env), flush=True)
    runner = Runner(args, device, dtype, cases(args.tiny))
    runner.results["env"] = env
    if device.type == "cuda":
        if args.ceilings:
            runner.results["ceilings"] = ceilings(device)
            torch.cuda.empty_cache()
            c = runner.results["ceilings"]
            print(
                f"ceilings: copy {c['copy_bytes_per_s'] / 1e12:.2f} TB/s, bf16 matmul "
                f"{c['bf16_flops_per_s'] / 1e12:.0f} TFLOP/s",
                flush=True,
            )
    with torch.no_grad():
        runner.run(plan)  # type: ignore[arg-type]
    runner.results["elapsed_s"] = round(runner.elapsed(), 1)
    runner.save()
    print(report(runner.results), flush=True)
    return runner.results


if __name__ == "__main__":
    main()
