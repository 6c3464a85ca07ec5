"""Triton kernels for the denoising step of a SmolVLA-class expert (issue #8).

At batch 1 a denoising step is 16 expert layers over 32 action tokens: every product has 32 rows,
so the step is bound by how many kernels it launches and how well each streams its weights, not by
arithmetic (bench/NOTES.md, the kernel profile of session 6). Two kernels cut both:

- ``expert_attention``: one kernel per layer for what took SDPA (cuDNN), a memset and the layout
  kernels around it: RoPE of the queries (and of the action tokens' keys), grouped-query heads read
  in place from the fused q|k|v projection, the prefix K/V read unexpanded, the prefix's additive
  mask and the causal mask of the action tokens applied inside, output written as (B, N, H * D)
  for the output projection.
- ``skinny_linear``: ``x @ w.T`` for few rows, one program per block of output columns, each
  streaming its slice of the weights once, with the layer's elementwise work inside: the RMS norm
  before (``norm``), SwiGLU on a gate|up weight (``gated``: gate and up never written), the
  residual after (``res``). The tile shape (and whether to run it swapped, weight rows on the MMA's
  long side) is chosen per shape by timing, with cuBLAS plus separate elementwise kernels among
  the candidates.

Each has a one-block form and a split form, chosen per shape by timing: the product split over K
(each program one slice as a single tile) and the attention over key blocks, the block's last
program merging the float32 partials in order from a per-device workspace (so split launches on a
device run on one stream at a time, as the engine runs them). On Hopper every kernel uses
programmatic dependent launch (``PDL``): the weight tiles and the prefix K/V are loaded before
waiting on the previous kernel, so they stream while it finishes.

Both are ``torch.library`` custom ops (opaque to inductor, recorded by CUDA graphs) with a plain
PyTorch implementation on the CPU. ``TRITON_INTERPRET=1`` runs the Triton code on CPU tensors,
which is how CI checks the kernels themselves (tests/accel/test_kernels.py).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

try:
    import triton
    import triton.language as tl
except ImportError:  # pragma: no cover - triton ships with CUDA builds of torch
    triton = None  # type: ignore[assignment]

INTERPRET = os.environ.get("TRITON_INTERPRET", "0") == "1"
MAX_ROWS = 256  # skinny_linear's kernel serves at most this many rows (more: F.linear)
# Programmatic dependent launch on Hopper and later (each kernel's start overlaps the previous
# kernel's end); PLUG_VLA_PDL=0 turns it off. Read when a kernel is launched (or captured).
PDL = os.environ.get("PLUG_VLA_PDL", "1") == "1"
AttnConfig = tuple[int, int, int] | tuple[str, int, int]
MMConfig = tuple[int, int, int, int, int, bool] | tuple[str, int, int, int, bool] | None


def available(device: torch.device | str) -> bool:
    """Whether the Triton kernels can run on ``device`` (CUDA, or any device when interpreting)."""
    return triton is not None and (torch.device(device).type == "cuda" or INTERPRET)


# ---------------------------------------------------------------------------------------------
# Reference (what the kernels compute, in PyTorch): the CPU path and the tests' oracle
# ---------------------------------------------------------------------------------------------


def rms(x: Tensor, w: Tensor, eps: float) -> Tensor:
    """RMS norm, rounded as lerobot's (float32 statistics, scaled in ``x``'s dtype)."""
    h = x.float()
    h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + eps)
    return w * h.to(x.dtype)


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotary embedding in float32 (lerobot's apply_rope); ``cos``/``sin`` broadcast over ``x``."""
    d = x.shape[-1] // 2
    xf = x.float()
    x1, x2 = xf[..., :d], xf[..., d:]
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], -1).to(x.dtype)


def _rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """x (B, N, h, D), cos/sin (B, N, D / 2): ``apply_rope`` with the heads second-last."""
    return apply_rope(x, cos[:, :, None], sin[:, :, None])


def attention_reference(
    q: Tensor, k_pre: Tensor, v_pre: Tensor, mask: Tensor, cos: Tensor, sin: Tensor,
    k_suf: Tensor | None = None, v_suf: Tensor | None = None,
) -> Tensor:  # fmt: skip
    """See ``expert_attention``."""
    b, n, h, d = q.shape
    q = _rope(q, cos, sin).transpose(1, 2)
    kp = k_pre.repeat_interleave(h // k_pre.shape[1], 1)
    vp = v_pre.repeat_interleave(h // v_pre.shape[1], 1)
    add = mask.to(q.dtype)[:, None, None, :].expand(b, 1, n, -1)
    if k_suf is not None and v_suf is not None:
        g = h // k_suf.shape[2]
        ks = _rope(k_suf, cos, sin).transpose(1, 2).repeat_interleave(g, 1)
        vs = v_suf.transpose(1, 2).repeat_interleave(g, 1)
        kp, vp = torch.cat([kp, ks], 2), torch.cat([vp, vs], 2)
        causal = torch.ones(n, n, dtype=torch.bool, device=q.device).tril()
        cadd = torch.zeros(n, n, dtype=q.dtype, device=q.device).masked_fill(
            ~causal, torch.finfo(q.dtype).min
        )
        add = torch.cat([add, cadd.expand(b, 1, n, n)], -1)
    o = F.scaled_dot_product_attention(q, kp, vp, attn_mask=add)
    return o.transpose(1, 2).reshape(b, n, h * d)


def linear_reference(
    x: Tensor, w: Tensor, gated: bool = False, norm: Tensor | None = None, eps: float = 1e-6,
    res: Tensor | None = None,
) -> Tensor:  # fmt: skip
    """See ``skinny_linear``."""
    if norm is not None:
        x = rms(x, norm, eps)
    y = F.linear(x, w)
    if gated:
        g, u = y.chunk(2, -1)
        y = F.silu(g) * u
    return y if res is None else res + y


# ---------------------------------------------------------------------------------------------
# Triton kernels
# ---------------------------------------------------------------------------------------------

if triton is not None:

    @triton.jit
    def _dot(a, b, PREC: tl.constexpr):
        """tl.dot; PREC "upcast": in float32 (the interpreter multiplies bfloat16 wrongly)."""
        if PREC == "upcast":
            r = tl.dot(a.to(tl.float32), b.to(tl.float32), input_precision="ieee")
        else:
            r = tl.dot(a, b, input_precision=PREC)
        return r

    @triton.jit
    def _rope_rows(ptr, rd, rot, sd, m, cos, sin, sign, dt: tl.constexpr):
        """Rows at ``ptr`` (columns ``rd``, stride ``sd``) rotated by RoPE, rounded to ``dt`` (the
        reference rounds there); ``rot`` is each column's RoPE partner, ``sign`` its sign."""
        x = tl.load(ptr + rd[None, :] * sd, mask=m, other=0.0).to(tl.float32)
        xr = tl.load(ptr + rot[None, :] * sd, mask=m, other=0.0).to(tl.float32)
        return (x * cos + sign * xr * sin).to(dt)

    @triton.jit
    def _rope_queries(Q, COS, SIN, b, h, rq, rd, NQ, sqb, sqn, sqh, sqd, scb, scn, scd, D: tl.constexpr):
        """Head ``h``'s query rows after RoPE, with what the action keys' RoPE reuses: the rows'
        cos / sin, each column's RoPE partner and sign, the valid-row mask."""
        half = D // 2
        rot = (rd + half) % D  # RoPE's partner column
        sign = tl.where(rd < half, -1.0, 1.0)
        cs_off = b * scb + rq[:, None] * scn + (rd % half)[None, :] * scd
        qm = rq[:, None] < NQ
        cos = tl.load(COS + cs_off, mask=qm, other=0.0)
        sin = tl.load(SIN + cs_off, mask=qm, other=0.0)
        q = _rope_rows(
            Q + b * sqb + rq[:, None] * sqn + h * sqh, rd, rot, sqd, qm, cos, sin, sign, Q.dtype.element_ty
        )
        return q, cos, sin, rot, sign, qm

    @triton.jit
    def _softmax_step(s, v, m_i, l_i, acc, PREC: tl.constexpr):
        """One block of keys into the running (max, sum, output) of an online softmax."""
        m_new = tl.maximum(m_i, tl.max(s, 1))
        alpha = tl.exp(m_i - m_new)
        p = tl.exp(s - m_new[:, None])
        l_i = l_i * alpha + tl.sum(p, 1)
        acc = acc * alpha[:, None] + _dot(p.to(v.dtype), v, PREC)
        return m_new, l_i, acc

    @triton.jit
    def _softmax_block(s, v, PREC: tl.constexpr):
        """One block of scores alone: its row max, row sum and unnormalized output (a partial)."""
        m = tl.max(s, 1)
        p = tl.exp(s - m[:, None])
        return m, tl.sum(p, 1), _dot(p.to(v.dtype), v, PREC)

    @triton.jit
    def _arrive(CNT, blk):
        """Count this program's partial (already written) in block ``blk``; returns how many came
        before it, so the block's last program (which merges, then resets the count) sees S - 1."""
        tl.debug_barrier()  # every thread's partial written before the count says so
        return tl.atomic_add(CNT + blk, 1, sem="acq_rel", scope="gpu")

    @triton.jit
    def _gdc():
        """Programmatic dependent launch (Hopper): wait for the previous kernel to finish (its writes
        visible), then let the next one launch, so that its start (and its weight loads) overlap this
        kernel's work instead of following it. Nothing this kernel writes, nor anything the previous
        kernel wrote, may be touched before this."""
        tl.extra.cuda.gdc_wait()
        tl.extra.cuda.gdc_launch_dependents()

    @triton.jit
    def _mm_finish(
        acc, acc2, ss, Y, R, rm, rn, mm, nm, sym, srm, K, eps,
        GATED: tl.constexpr, NORM: tl.constexpr, RES: tl.constexpr,
    ):  # fmt: skip
        """The product's epilogue: RMS scale (rows' sums of squares ``ss``), SwiGLU, residual, store."""
        dt = Y.dtype.element_ty
        if NORM:
            rstd = 1.0 / tl.sqrt(ss / K + eps)
            acc = acc * rstd[:, None]
            acc2 = acc2 * rstd[:, None]
        if GATED:
            g = acc.to(dt).to(tl.float32)  # the reference rounds gate and up first
            acc = g / (1.0 + tl.exp(-g)) * acc2.to(dt).to(tl.float32)
        om = mm[:, None] & nm[None, :]
        if RES:
            r = tl.load(R + rm[:, None] * srm + rn[None, :], mask=om, other=0.0).to(tl.float32)
            acc = acc.to(dt).to(tl.float32) + r
        tl.store(Y + rm[:, None] * sym + rn[None, :], acc.to(dt), mask=om)

    @triton.jit
    def _attn_kernel(
        Q, KP, VP, KS, VS, MASK, COS, SIN, OUT,
        sqb, sqn, sqh, sqd, skpb, skph, skpn, skpd, svpb, svph, svpn, svpd, sksb, sksn, sksh, sksd,
        svsb, svsn, svsh, svsd, smb, smp, scb, scn, scd, sob, son,
        NQ, NP, scale,
        H: tl.constexpr, GP: tl.constexpr, GS: tl.constexpr, D: tl.constexpr, BQ: tl.constexpr,
        BK: tl.constexpr, JOINT: tl.constexpr, PREC: tl.constexpr, PDL: tl.constexpr,
    ):  # fmt: skip
        """One program per (batch, head): all NQ query rows against the prefix keys in blocks of BK
        (additive mask), then, for joint layers, the action tokens' own keys (causal)."""
        if PDL:
            _gdc()
        pid = tl.program_id(0)
        b = pid // H
        h = pid % H
        rq = tl.arange(0, BQ)
        rd = tl.arange(0, D)
        q, cos, sin, rot, sign, qm = _rope_queries(
            Q, COS, SIN, b, h, rq, rd, NQ, sqb, sqn, sqh, sqd, scb, scn, scd, D
        )
        m_i = tl.full((BQ,), -3.0e38, tl.float32)
        l_i = tl.zeros((BQ,), tl.float32)
        acc = tl.zeros((BQ, D), tl.float32)
        hp = h // GP
        for start in range(0, NP, BK):
            rk = start + tl.arange(0, BK)
            km = rk < NP
            k = tl.load(
                KP + b * skpb + hp * skph + rk[:, None] * skpn + rd[None, :] * skpd,
                mask=km[:, None],
                other=0.0,
            )
            v = tl.load(
                VP + b * svpb + hp * svph + rk[:, None] * svpn + rd[None, :] * svpd,
                mask=km[:, None],
                other=0.0,
            )
            add = tl.load(MASK + b * smb + rk * smp, mask=km, other=-3.0e38).to(tl.float32)
            s = _dot(q, tl.trans(k), PREC) * scale + add[None, :]
            m_i, l_i, acc = _softmax_step(s, v, m_i, l_i, acc, PREC)
        if JOINT:
            hs = h // GS
            k = _rope_rows(
                KS + b * sksb + rq[:, None] * sksn + hs * sksh,
                rd,
                rot,
                sksd,
                qm,
                cos,
                sin,
                sign,
                Q.dtype.element_ty,
            )
            v = tl.load(
                VS + b * svsb + rq[:, None] * svsn + hs * svsh + rd[None, :] * svsd, mask=qm, other=0.0
            )
            s = _dot(q, tl.trans(k), PREC) * scale
            ok = (rq[None, :] <= rq[:, None]) & (rq[None, :] < NQ)
            s = tl.where(ok, s, -3.0e38)
            m_i, l_i, acc = _softmax_step(s, v, m_i, l_i, acc, PREC)
        out = acc / l_i[:, None]
        tl.store(
            OUT + b * sob + rq[:, None] * son + h * D + rd[None, :], out.to(OUT.dtype.element_ty), mask=qm
        )

    @triton.jit
    def _attn_split_kernel(
        Q, KP, VP, KS, VS, MASK, COS, SIN, OUT, WS, CNT,
        sqb, sqn, sqh, sqd, skpb, skph, skpn, skpd, svpb, svph, svpn, svpd, sksb, sksn, sksh, sksd,
        svsb, svsn, svsh, svsd, smb, smp, scb, scn, scd, sob, son,
        NQ, NP, scale,
        H: tl.constexpr, GP: tl.constexpr, GS: tl.constexpr, D: tl.constexpr, BQ: tl.constexpr,
        BK: tl.constexpr, NB: tl.constexpr, JOINT: tl.constexpr, PREC: tl.constexpr, PDL: tl.constexpr,
    ):  # fmt: skip
        """``_attn_kernel`` split over keys: program (batch * head, j) takes the prefix's key block j
        (j < NB) or, for joint layers, the action tokens' own keys (j == NB), so that a layer runs
        H * (NB + JOINT) programs instead of H. The prefix block is loaded before the PDL wait (the
        prefix K/V and mask are written once per chunk, never by the kernel just before). Each
        program leaves its softmax partial (row max, row sum, unnormalized output) in the
        workspace and counts itself; the head's last program merges the partials in block order."""
        pid = tl.program_id(0)
        j = tl.program_id(1)
        b = pid // H
        h = pid % H
        hp = h // GP
        rq = tl.arange(0, BQ)
        rd = tl.arange(0, D)
        rk = j * BK + tl.arange(0, BK)
        km = rk < NP  # empty for the action-token program (j == NB)
        k = tl.load(
            KP + b * skpb + hp * skph + rk[:, None] * skpn + rd[None, :] * skpd, mask=km[:, None], other=0.0
        )
        v = tl.load(
            VP + b * svpb + hp * svph + rk[:, None] * svpn + rd[None, :] * svpd, mask=km[:, None], other=0.0
        )
        add = tl.load(MASK + b * smb + rk * smp, mask=km, other=-3.0e38).to(tl.float32)
        if PDL:
            _gdc()
        q, cos, sin, rot, sign, qm = _rope_queries(
            Q, COS, SIN, b, h, rq, rd, NQ, sqb, sqn, sqh, sqd, scb, scn, scd, D
        )
        if j < NB:
            m_i, l_i, acc = _softmax_block(_dot(q, tl.trans(k), PREC) * scale + add[None, :], v, PREC)
        else:
            hs = h // GS
            ka = _rope_rows(
                KS + b * sksb + rq[:, None] * sksn + hs * sksh, rd, rot, sksd, qm, cos, sin, sign,
                Q.dtype.element_ty,
            )  # fmt: skip
            va = tl.load(
                VS + b * svsb + rq[:, None] * svsn + hs * svsh + rd[None, :] * svsd, mask=qm, other=0.0
            )
            sa = _dot(q, tl.trans(ka), PREC) * scale
            sa = tl.where((rq[None, :] <= rq[:, None]) & (rq[None, :] < NQ), sa, -3.0e38)
            m_i, l_i, acc = _softmax_block(sa, va, PREC)
        SK: tl.constexpr = NB + JOINT
        slot: tl.constexpr = BQ * D + 2 * BQ
        base = WS + (pid * SK + j) * slot
        off = rq[:, None] * D + rd[None, :]
        tl.store(base + off, acc)
        tl.store(base + BQ * D + rq, m_i)
        tl.store(base + BQ * D + BQ + rq, l_i)
        if _arrive(CNT, pid) == SK - 1:
            m = tl.full((BQ,), -3.0e38, tl.float32)
            tot = tl.zeros((BQ,), tl.float32)
            o = tl.zeros((BQ, D), tl.float32)
            for i in tl.static_range(SK):
                part = WS + (pid * SK + i) * slot
                mp = tl.load(part + BQ * D + rq, cache_modifier=".cg")
                m_new = tl.maximum(m, mp)
                a, ap = tl.exp(m - m_new), tl.exp(mp - m_new)
                tot = tot * a + tl.load(part + BQ * D + BQ + rq, cache_modifier=".cg") * ap
                o = o * a[:, None] + tl.load(part + off, cache_modifier=".cg") * ap[:, None]
                m = m_new
            tl.atomic_xchg(CNT + pid, 0)
            out = o / tot[:, None]
            tl.store(
                OUT + b * sob + rq[:, None] * son + h * D + rd[None, :], out.to(OUT.dtype.element_ty),
                mask=qm,
            )  # fmt: skip

    @triton.jit
    def _mm_kernel(
        X, W, Y, NW, R, M, N, K, sxm, sxk, swn, swk, sym, srm, UP, eps,
        BM: tl.constexpr, BN: tl.constexpr, BK: tl.constexpr, GATED: tl.constexpr, NORM: tl.constexpr,
        RES: tl.constexpr, PREC: tl.constexpr, SWAP: tl.constexpr, PDL: tl.constexpr,
    ):  # fmt: skip
        """Y[:, cols] = X @ W[cols].T for one block of BN columns (and BM rows). GATED: W's rows
        ``UP + cols`` are the up projection and Y = silu(X @ W[cols].T) * (X @ W[UP + cols].T).
        NORM: X RMS-normalized with weight NW, in the same pass: rms(x) @ W.T = rstd * ((x * NW) @
        W.T), the rows' sums of squares gathered as their blocks stream by. RES: Y += R. SWAP:
        computed as (W @ X.T).T, the weight rows as the MMA's long side (Hopper's warpgroup MMA
        wants 64 of them; the 16-32 activation rows are the short side), as cuBLAS does here."""
        if PDL:
            _gdc()
        pn = tl.program_id(0)
        pm = tl.program_id(1)
        rm = pm * BM + tl.arange(0, BM)
        rn = pn * BN + tl.arange(0, BN)
        rk = tl.arange(0, BK)
        mm = rm < M
        nm = rn < N
        dt = Y.dtype.element_ty
        ss = tl.zeros((BM,), tl.float32)
        if SWAP:
            acc = tl.zeros((BN, BM), tl.float32)
            acc2 = tl.zeros((BN, BM), tl.float32)
        else:
            acc = tl.zeros((BM, BN), tl.float32)
            acc2 = tl.zeros((BM, BN), tl.float32)
        for k0 in range(0, K, BK):
            kk = k0 + rk
            km = kk < K
            x = tl.load(X + rm[:, None] * sxm + kk[None, :] * sxk, mask=mm[:, None] & km[None, :], other=0.0)
            if NORM:
                xf = x.to(tl.float32)
                ss += tl.sum(xf * xf, 1)
                nw = tl.load(NW + kk, mask=km, other=0.0).to(tl.float32)
                x = (xf * nw[None, :]).to(dt)
            w = tl.load(W + rn[:, None] * swn + kk[None, :] * swk, mask=nm[:, None] & km[None, :], other=0.0)
            if SWAP:
                acc += _dot(w, tl.trans(x), PREC)
            else:
                acc += _dot(x, tl.trans(w), PREC)
            if GATED:
                u = tl.load(
                    W + (UP + rn[:, None]) * swn + kk[None, :] * swk,
                    mask=nm[:, None] & km[None, :],
                    other=0.0,
                )
                if SWAP:
                    acc2 += _dot(u, tl.trans(x), PREC)
                else:
                    acc2 += _dot(x, tl.trans(u), PREC)
        if SWAP:
            acc = tl.trans(acc)
            acc2 = tl.trans(acc2)
        _mm_finish(acc, acc2, ss, Y, R, rm, rn, mm, nm, sym, srm, K, eps, GATED, NORM, RES)

    @triton.jit
    def _mm_split_kernel(
        X, W, Y, NW, R, WS, CNT, M, N, K, sxm, sxk, swn, swk, sym, srm, UP, eps, slot,
        BM: tl.constexpr, BN: tl.constexpr, KS: tl.constexpr, S: tl.constexpr, GATED: tl.constexpr,
        NORM: tl.constexpr, RES: tl.constexpr, PREC: tl.constexpr, SWAP: tl.constexpr, PDL: tl.constexpr,
    ):  # fmt: skip
        """``_mm_kernel`` split over K: program (n, s, m) multiplies one KS-wide slice of K as a
        single tile, so that S times as many programs stream the weights (at 32 rows a product has
        too few column blocks to keep the card's memory busy). Its weight tile is loaded before the
        PDL wait: weights are constant, so those loads overlap the previous kernel. With S > 1 each
        program leaves its float32 partial (and its rows' partial sums of squares) in slot
        ``(block, s)`` of the workspace WS and counts itself in CNT[block]; the block's last program
        adds the S partials in slice order (the result does not depend on which finished last), runs
        the epilogue and resets the count for the next launch."""
        pn = tl.program_id(0)
        ps = tl.program_id(1)
        pm = tl.program_id(2)
        rn = pn * BN + tl.arange(0, BN)
        kk = ps * KS + tl.arange(0, KS)
        nm = rn < N
        km = kk < K
        wm = nm[:, None] & km[None, :]
        w = tl.load(W + rn[:, None] * swn + kk[None, :] * swk, mask=wm, other=0.0)
        u = w
        if GATED:
            u = tl.load(W + (UP + rn[:, None]) * swn + kk[None, :] * swk, mask=wm, other=0.0)
        if PDL:
            _gdc()
        rm = pm * BM + tl.arange(0, BM)
        mm = rm < M
        dt = Y.dtype.element_ty
        x = tl.load(X + rm[:, None] * sxm + kk[None, :] * sxk, mask=mm[:, None] & km[None, :], other=0.0)
        ss = tl.zeros((BM,), tl.float32)
        if NORM:
            xf = x.to(tl.float32)
            ss = tl.sum(xf * xf, 1)
            nw = tl.load(NW + kk, mask=km, other=0.0).to(tl.float32)
            x = (xf * nw[None, :]).to(dt)
        if SWAP:
            acc = tl.trans(_dot(w, tl.trans(x), PREC))
        else:
            acc = _dot(x, tl.trans(w), PREC)
        acc2 = acc
        if GATED:
            if SWAP:
                acc2 = tl.trans(_dot(u, tl.trans(x), PREC))
            else:
                acc2 = _dot(x, tl.trans(u), PREC)
        if S == 1:
            _mm_finish(acc, acc2, ss, Y, R, rm, rn, mm, nm, sym, srm, K, eps, GATED, NORM, RES)
        else:
            blk = pm * tl.num_programs(0) + pn
            ro = tl.arange(0, BM)
            off = ro[:, None] * BN + tl.arange(0, BN)[None, :]
            base = WS + (blk * S + ps) * slot
            tl.store(base + off, acc)
            if GATED:
                tl.store(base + BM * BN + off, acc2)
            if NORM:
                tl.store(base + 2 * BM * BN + ro, ss)
            if _arrive(CNT, blk) == S - 1:
                acc = tl.zeros((BM, BN), tl.float32)
                acc2 = tl.zeros((BM, BN), tl.float32)
                ss = tl.zeros((BM,), tl.float32)
                for i in tl.static_range(S):
                    part = WS + (blk * S + i) * slot
                    acc += tl.load(part + off, cache_modifier=".cg")
                    if GATED:
                        acc2 += tl.load(part + BM * BN + off, cache_modifier=".cg")
                    if NORM:
                        ss += tl.load(part + 2 * BM * BN + ro, cache_modifier=".cg")
                tl.atomic_xchg(CNT + blk, 0)
                _mm_finish(acc, acc2, ss, Y, R, rm, rn, mm, nm, sym, srm, K, eps, GATED, NORM, RES)

    # Looped (BM, BN, BK, warps, stages, swap); split-K ("split", BN, KS, warps, swap); or None for
    # PyTorch (cuBLAS and separate elementwise kernels): timed once per (rows, N, K, gated, norm) on
    # the device; the interpreter (CPU tests) runs the first and, in the tests, every one
    MM_CONFIGS: list[MMConfig] = [
        (32, 64, 128, 4, 3, True), (32, 16, 128, 4, 4, False), (16, 32, 128, 4, 4, False),
        (16, 64, 128, 4, 4, False), (32, 32, 128, 4, 4, False), (16, 16, 256, 4, 3, False),
        (16, 32, 256, 4, 3, False), (32, 64, 64, 4, 3, False), (32, 16, 256, 4, 3, False),
        (32, 64, 64, 4, 4, True), (16, 64, 128, 4, 3, True), (32, 128, 64, 4, 3, True), (32, 64, 256, 4, 2, True),
        (32, 32, 128, 4, 3, True), None,
    ] + [
        ("split", bn, ks, 4 if bn * ks <= 8192 else 8, swap)
        for swap, bns in ((False, (16, 32, 64)), (True, (64, 128)))
        for bn in bns
        for ks in (64, 128, 256, 512)
    ]  # fmt: skip
    _MM_TUNED: dict[tuple[int, ...], MMConfig] = {}
    # One program per head (BK, warps, stages; 256 keys: the whole prefix of a G0Tiny chunk in one
    # block) or split over key blocks ("split", BK, warps)
    ATTN_CONFIGS: list[AttnConfig] = [
        (64, 4, 2), (256, 4, 1), (256, 8, 1), (128, 4, 2), (32, 4, 3), (128, 8, 2),
        ("split", 64, 4), ("split", 32, 4), ("split", 128, 4), ("split", 128, 8), ("split", 16, 4),
    ]  # fmt: skip
    _ATTN_TUNED: dict[tuple[int, ...], AttnConfig] = {}


def _block_q(n: int) -> int:
    return max(16, triton.next_power_of_2(n))


def _attn_launch(
    q: Tensor, k_pre: Tensor, v_pre: Tensor, mask: Tensor, cos: Tensor, sin: Tensor,
    k_suf: Tensor | None, v_suf: Tensor | None,
) -> Tensor:  # fmt: skip
    if cos.stride() != sin.stride():
        raise ValueError("expert_attention: cos and sin must share their strides")
    b, n, h, d = q.shape
    o = torch.empty(b, n, h * d, dtype=q.dtype, device=q.device)
    joint = k_suf is not None and v_suf is not None
    key = (b, n, h, d, k_pre.shape[1], k_pre.shape[2], int(joint), q.dtype.itemsize)

    def bench(copies: int) -> Callable[[AttnConfig, int], None]:
        kv = [(k_pre, v_pre)] + [(k_pre.clone(), v_pre.clone()) for _ in range(copies - 1)]
        return lambda c, i: _attn_run(q, *kv[i], mask, cos, sin, k_suf, v_suf, o, c)

    nbytes = 2 * k_pre.numel() * k_pre.element_size()
    cfg = _tuned(_ATTN_TUNED, key, ATTN_CONFIGS, q, bench, nbytes)
    _attn_run(q, k_pre, v_pre, mask, cos, sin, k_suf, v_suf, o, cfg)
    return o


def _attn_run(
    q: Tensor, k_pre: Tensor, v_pre: Tensor, mask: Tensor, cos: Tensor, sin: Tensor,
    k_suf: Tensor | None, v_suf: Tensor | None, o: Tensor, cfg: AttnConfig,
) -> None:  # fmt: skip
    b, n, h, d = q.shape
    joint = k_suf is not None and v_suf is not None
    ks = k_suf if k_suf is not None and joint else q
    vs = v_suf if v_suf is not None and joint else q
    args = (
        *q.stride(), *k_pre.stride(), *v_pre.stride(), *ks.stride(), *vs.stride(), *mask.stride(),
        *cos.stride(), *o.stride()[:2], n, k_pre.shape[2], 1.0 / d**0.5,
    )  # fmt: skip
    pdl = _pdl(q)
    flags = dict(
        H=h, GP=h // k_pre.shape[1], GS=h // ks.shape[2], D=d, BQ=_block_q(n), JOINT=joint,
        PREC=_precision(q), PDL=pdl,
    )  # fmt: skip
    if cfg[0] == "split":
        _, bk, warps = cfg
        nb = triton.cdiv(k_pre.shape[2], bk)
        grid = (b * h, nb + joint)
        ws, cnt = _split_buffers(q.device, b * h * (nb + joint) * (_block_q(n) * (d + 2)), b * h)
        _attn_split_kernel[grid](
            q, k_pre, v_pre, ks, vs, mask, cos, sin, o, ws, cnt, *args, BK=bk, NB=nb, **flags,
            num_warps=warps, num_stages=1, launch_pdl=pdl,
        )  # fmt: skip
        return
    bk, warps, stages = cfg
    _attn_kernel[(b * h,)](
        q, k_pre, v_pre, ks, vs, mask, cos, sin, o, *args, BK=bk, **flags, num_warps=warps,
        num_stages=stages, launch_pdl=pdl,
    )  # fmt: skip


def _tuned(
    cache: dict, key: tuple, configs: list, x: Tensor, bench: Callable[[int], Callable[[Any, int], None]],
    nbytes: int,
) -> Any:  # fmt: skip
    """The fastest of ``configs`` for ``key``, chosen once on first use (outside CUDA graph capture;
    the interpreter and the CPU take the first). ``bench(copies)`` returns ``run(cfg, i)``: one launch
    reading the i-th of ``copies`` copies of the operands that stay put across the chunk's calls
    (weights, prefix K/V: ``nbytes`` each); each candidate is timed as the chunk runs it
    (``_graph_time``)."""
    if key in cache:
        return cache[key]
    if INTERPRET or x.device.type != "cuda":
        return configs[0]
    if torch.cuda.is_current_stream_capturing():
        raise RuntimeError(
            "plug_vla.accel.kernels: shape first seen during CUDA graph capture; run once before"
        )
    copies = min(128, max(2, -(-_COLD_BYTES // max(nbytes, 1))))
    run = bench(copies)
    best, best_t, err = configs[0], float("inf"), None
    for cfg in configs:
        try:
            t = _graph_time(lambda i, c=cfg: run(c, i), copies)
        except Exception as e:  # noqa: BLE001 - a config the card cannot run (shared memory) is skipped
            err = e
            continue
        TIMINGS.setdefault(key, {})[str(cfg)] = round(t, 2)
        if t < best_t:
            best, best_t = cfg, t
    if best_t == float("inf"):
        raise RuntimeError(f"plug_vla.accel.kernels: no candidate ran for {key}") from err
    cache[key] = best
    return best


TIMINGS: dict[tuple, dict[str, float]] = {}  # key -> microseconds per launch of each config tried


def _graph_time(fn: Callable[[int], None], copies: int, reps: int = 5) -> float:
    """Microseconds per launch of ``fn`` as the chunk meets it: launches back to back in a CUDA graph
    (with PDL, each one's start overlapping the previous one's end), launch i reading operand copy
    ``i % copies``; the copies together exceed L2 twice over, so each launch finds its weights cold,
    as the chunk does after the other layers' weights streamed through (median of ``reps``)."""
    n = max(20, copies)
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        for i in range(min(copies, 2)):
            fn(i)  # compile and warm outside the capture
    torch.cuda.current_stream().wait_stream(s)
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        for i in range(n):
            fn(i % copies)
    g.replay()
    times = []
    for _ in range(reps):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        g.replay()
        b.record()
        b.synchronize()
        times.append(a.elapsed_time(b) * 1e3 / n)
    return sorted(times)[reps // 2]


_COLD_BYTES = 100 * 2**20  # twice an H100's L2 (50 MB)


def _precision(x: Tensor) -> str:
    """float32 inputs multiply exactly (the engine's float32 mode is its parity reference); the
    interpreter multiplies in float32."""
    return "upcast" if INTERPRET else "ieee" if x.dtype == torch.float32 else "tf32"


def _pdl(x: Tensor) -> bool:
    """Whether this launch uses programmatic dependent launch (``PDL`` and a Hopper or later card)."""
    if not PDL or INTERPRET or x.device.type != "cuda":
        return False
    if x.device not in _CAPABILITY:
        _CAPABILITY[x.device] = torch.cuda.get_device_capability(x.device)[0]
    return _CAPABILITY[x.device] >= 9


_CAPABILITY: dict[torch.device, int] = {}


def _rows_block(m: int) -> int:
    return min(64, max(16, triton.next_power_of_2(m)))


def _split_buffers(device: torch.device, floats: int, blocks: int) -> tuple[Tensor, Tensor]:
    """The split-K kernel's float32 workspace and per-block counts (zero between launches) on
    ``device``: allocated once at a fixed size and never moved, since CUDA graphs keep their
    addresses. Launches on one device share them, so split-K products run on one stream at a time
    (as the engine runs them). A launch needing more raises (the tuner then skips that tiling)."""
    if device not in _SPLIT:
        _SPLIT[device] = (
            torch.empty(_SPLIT_FLOATS, dtype=torch.float32, device=device),
            torch.zeros(_SPLIT_BLOCKS, dtype=torch.int32, device=device),
        )
    if floats > _SPLIT_FLOATS or blocks > _SPLIT_BLOCKS:
        raise ValueError(f"split-K launch needs {floats} floats and {blocks} counts, over the workspace")
    return _SPLIT[device]


_SPLIT: dict[torch.device, tuple[Tensor, Tensor]] = {}
_SPLIT_FLOATS, _SPLIT_BLOCKS = 4 * 2**20, 4096  # 16 MB and 16 KB per device


def _mm_run(
    x: Tensor, w: Tensor, y: Tensor, n: int, gated: bool, norm: Tensor | None, eps: float,
    res: Tensor | None, cfg: MMConfig,
) -> None:  # fmt: skip
    if cfg is None:
        y.copy_(linear_reference(x, w, gated, norm, eps, res))
        return
    m, k = x.shape
    pdl = _pdl(x)
    common = (
        m, n, k, *x.stride(), *w.stride(), y.stride(0), res.stride(0) if res is not None else 0,
        n if gated else 0, eps,
    )  # fmt: skip
    flags = dict(GATED=gated, NORM=norm is not None, RES=res is not None, PREC=_precision(x), PDL=pdl)
    nw, r = norm if norm is not None else x, res if res is not None else y
    if cfg[0] == "split":
        _, bn, ks, warps, swap = cfg
        bm, s = _rows_block(m), triton.cdiv(k, ks)
        grid = (triton.cdiv(n, bn), s, triton.cdiv(m, bm))
        slot = 2 * bm * bn + bm
        ws, cnt = _split_buffers(x.device, grid[0] * grid[2] * s * slot, grid[0] * grid[2])
        _mm_split_kernel[grid](
            x, w, y, nw, r, ws, cnt, *common, slot, BM=bm, BN=bn, KS=ks, S=s, SWAP=swap, **flags,
            num_warps=warps, num_stages=1, launch_pdl=pdl,
        )  # fmt: skip
        return
    bm, bn, bk, warps, stages, swap = cfg
    grid = (triton.cdiv(n, bn), triton.cdiv(m, bm))
    _mm_kernel[grid](
        x, w, y, nw, r, *common, BM=bm, BN=bn, BK=bk, SWAP=swap, **flags, num_warps=warps,
        num_stages=stages, launch_pdl=pdl,
    )  # fmt: skip


def _fits(cfg: MMConfig, gated: bool) -> bool:
    """A split-K tile is held whole (no K loop): at most 32K weight elements (64 KB in bfloat16)."""
    return cfg is None or cfg[0] != "split" or cfg[1] * cfg[2] * (1 + gated) <= 32768


def _mm_launch(
    x: Tensor, w: Tensor, gated: bool, norm: Tensor | None, eps: float, res: Tensor | None
) -> Tensor:
    lead, k = x.shape[:-1], x.shape[-1]
    x2 = x.reshape(-1, k)
    n = w.shape[0] // 2 if gated else w.shape[0]
    r2 = None
    if res is not None:
        r2 = res.reshape(-1, n)
        if r2.stride(1) != 1:
            r2 = r2.contiguous()
    y = torch.empty(x2.shape[0], n, dtype=x.dtype, device=x.device)
    key = (x2.shape[0], n, k, int(gated), int(norm is not None), x.dtype.itemsize)
    configs = [c for c in MM_CONFIGS if _fits(c, gated)]

    def bench(copies: int) -> Callable[[MMConfig, int], None]:
        ws = [w] + [w.clone() for _ in range(copies - 1)]
        return lambda c, i: _mm_run(x2, ws[i], y, n, gated, norm, eps, None, c)

    cfg = _tuned(_MM_TUNED, key, configs, x2, bench, w.numel() * w.element_size())
    _mm_run(x2, w, y, n, gated, norm, eps, r2, cfg)
    return y.view(*lead, n)


# ---------------------------------------------------------------------------------------------
# The custom ops
# ---------------------------------------------------------------------------------------------


@torch.library.custom_op("plug_vla::expert_attention", mutates_args=())
def _attention_op(
    q: Tensor, k_pre: Tensor, v_pre: Tensor, mask: Tensor, cos: Tensor, sin: Tensor,
    k_suf: Tensor | None, v_suf: Tensor | None,
) -> Tensor:  # fmt: skip
    if available(q.device):
        return _attn_launch(q, k_pre, v_pre, mask, cos, sin, k_suf, v_suf)
    return attention_reference(q, k_pre, v_pre, mask, cos, sin, k_suf, v_suf)


@_attention_op.register_fake
def _(q, k_pre, v_pre, mask, cos, sin, k_suf, v_suf):  # noqa: ANN001, ANN202
    b, n, h, d = q.shape
    return q.new_empty(b, n, h * d)


@torch.library.custom_op("plug_vla::skinny_linear", mutates_args=())
def _linear_op(
    x: Tensor, w: Tensor, gated: bool, norm: Tensor | None, eps: float, res: Tensor | None
) -> Tensor:
    rows = x.numel() // x.shape[-1]
    if available(x.device) and rows <= MAX_ROWS:
        return _mm_launch(x, w, gated, norm, eps, res)
    return linear_reference(x, w, gated, norm, eps, res)


@_linear_op.register_fake
def _(x, w, gated, norm, eps, res):  # noqa: ANN001, ANN202
    n = w.shape[0] // 2 if gated else w.shape[0]
    return x.new_empty(*x.shape[:-1], n)


def expert_attention(
    q: Tensor, k_pre: Tensor, v_pre: Tensor, mask: Tensor, cos: Tensor, sin: Tensor,
    k_suf: Tensor | None = None, v_suf: Tensor | None = None,
) -> Tensor:  # fmt: skip
    """Attention of an expert layer's N action-token queries, in one kernel.

    ``q`` (B, N, H, D) before RoPE (a view into the fused projection is read in place); ``k_pre`` /
    ``v_pre`` (B, Hp, P, D) the prefix keys (after their RoPE) and values, Hp dividing H; ``mask``
    (B, P) additive over the prefix; ``cos`` / ``sin`` (B, N, D / 2) float32, applied to ``q`` and
    to ``k_suf``. With ``k_suf`` / ``v_suf`` (B, N, Hs, D) (joint layers) the queries also attend
    causally to the action tokens. Returns (B, N, H * D) in ``q``'s dtype."""
    return _attention_op(q, k_pre, v_pre, mask, cos, sin, k_suf, v_suf)


def skinny_linear(
    x: Tensor, w: Tensor, gated: bool = False, norm: Tensor | None = None, eps: float = 1e-6,
    res: Tensor | None = None,
) -> Tensor:  # fmt: skip
    """``F.linear(x, w)`` without bias for few rows (<= ``MAX_ROWS``; more fall back to PyTorch).
    ``gated``: ``w`` is gate|up stacked and the result ``silu(x @ gate.T) * (x @ up.T)``; ``norm``: ``x``
    RMS-normalized first with this weight and ``eps`` (the engine's ``rms``); ``res`` added to the result."""
    return _linear_op(x, w, gated, norm, eps, res)
