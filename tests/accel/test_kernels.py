"""plug_vla.accel.kernels: the Triton kernels themselves (run by Triton's interpreter on the CPU) against
their PyTorch reference, over the shapes the engine gives them and the awkward ones (rows, keys and
columns that fill no block, grouped heads, masked prefix keys, batch > 1); the custom ops' fake
(meta) implementations; and the engine computing the same chunk through them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from plug_vla.accel import kernels as K

REPO = Path(__file__).resolve().parents[2]

# run under TRITON_INTERPRET=1 (read when triton.jit decorates, so in a fresh interpreter)
KERNEL_CHECKS = r"""
import json, torch
from plug_vla.accel import kernels as K
assert K.INTERPRET and K.available("cpu")
torch.manual_seed(0)
out = []
for dt in (torch.float32, torch.bfloat16):
    for b, n, h, kvh, kvp, d, p in ((2, 6, 4, 2, 2, 16, 70), (1, 32, 6, 2, 3, 32, 104), (1, 32, 4, 4, 1, 16, 64)):
        qkv = torch.randn(b, n, (h + 2 * kvh) * d, dtype=dt)
        q, ks, vs = (t.unflatten(-1, (-1, d)) for t in qkv.split([h * d, kvh * d, kvh * d], -1))
        kp = torch.randn(b, n + p, kvp, d, dtype=dt).transpose(1, 2)[:, :, :p]  # strided, like the engine's
        vp = torch.randn(b, kvp, p, d, dtype=dt)
        valid = torch.rand(b, p) > 0.3
        valid[:, 0] = True
        mask = torch.zeros(b, p, dtype=dt).masked_fill(~valid, torch.finfo(dt).min)
        ang = torch.rand(b, n, d // 2) * 6
        for joint in (True, False):
            args = (q, kp, vp, mask, ang.cos(), ang.sin(), ks if joint else None, vs if joint else None)
            got, ref = K._attn_launch(*args), K.attention_reference(*args)
            err = ((got.float() - ref.float()).abs().max() / ref.float().abs().max()).item()
            out.append({"op": "attention", "dtype": str(dt), "shape": [b, n, h, kvh, kvp, d, p], "joint": joint, "err": err})
    for m, k, n in ((32, 48, 40), (6, 100, 64), (70, 64, 33)):
        x = torch.randn(m, k, dtype=dt)
        w = torch.randn(2 * n, k, dtype=dt)
        nw = torch.rand(k, dtype=dt) + 0.5
        for gated in (False, True):
            for norm in (None, nw):
                res = torch.randn(m, 2 * n, dtype=dt) if not gated else None
                got = K._mm_launch(x, w, gated, norm, 1e-6, res)
                ref = K.linear_reference(x, w, gated, norm, 1e-6, res)
                err = ((got.float() - ref.float()).abs().max() / ref.float().abs().max()).item()
                out.append({"op": "linear", "dtype": str(dt), "shape": [m, k, n], "gated": gated,
                            "norm": norm is not None, "err": err})
# every tile shape the device may choose, both orientations; K = 300 splits into 2-5 slices
x, w, nw = torch.randn(32, 300), torch.randn(80, 300), torch.rand(300) + 0.5
for cfg in K.MM_CONFIGS:
    for gated, norm, res in ((True, nw, None), (False, None, torch.randn(32, 80))):
        n = 40 if gated else 80
        y = torch.empty(32, n)
        K._mm_run(x, w, y, n, gated, norm, 1e-6, res, cfg)
        ref = K.linear_reference(x, w, gated, norm, 1e-6, res)
        err = ((y - ref).abs().max() / ref.abs().max()).item()
        out.append({"op": "linear", "dtype": "torch.float32", "config": str(cfg), "gated": gated, "err": err})
# every attention choice (split over key blocks among them), a fully masked key block included
b, n, h, kvh, d, p = 1, 32, 6, 2, 32, 104
qkv = torch.randn(b, n, (h + 2 * kvh) * d)
q, ks, vs = (t.unflatten(-1, (-1, d)) for t in qkv.split([h * d, kvh * d, kvh * d], -1))
kp, vp = torch.randn(b, kvh, p, d), torch.randn(b, kvh, p, d)
valid = torch.rand(b, p) > 0.3
valid[:, 0], valid[:, 32:64] = True, False
mask = torch.zeros(b, p).masked_fill(~valid, torch.finfo(torch.float32).min)
ang = torch.rand(b, n, d // 2) * 6
for cfg in K.ATTN_CONFIGS:
    for joint in (True, False):
        args = (q, kp, vp, mask, ang.cos(), ang.sin(), ks if joint else None, vs if joint else None)
        o = torch.empty(b, n, h * d)
        K._attn_run(*args, o, cfg)
        ref = K.attention_reference(*args)
        err = ((o - ref).abs().max() / ref.abs().max()).item()
        out.append({"op": "attention", "dtype": "torch.float32", "config": str(cfg), "joint": joint, "err": err})
# the split kernels leave every count at zero for the next launch
out.append({"op": "counts", "dtype": "torch.float32", "err": float(K._SPLIT[torch.device("cpu")][1].abs().sum())})
print("RESULT " + json.dumps(out))
"""


def interpreted(code: str, *args: str) -> str:
    env = {**os.environ, "TRITON_INTERPRET": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True, text=True,
                          timeout=600, cwd=REPO)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return proc.stdout


@pytest.mark.skipif(K.triton is None, reason="triton not installed")
def test_triton_kernels_match_their_reference_when_interpreted() -> None:
    line = next(x for x in interpreted(KERNEL_CHECKS).splitlines() if x.startswith("RESULT "))
    rows = json.loads(line.removeprefix("RESULT "))
    assert len(rows) == 2 * (3 * 2 + 3 * 4) + 2 * len(K.MM_CONFIGS) + 2 * len(K.ATTN_CONFIGS) + 1
    for r in rows:
        # float32: to rounding. bfloat16: loose, since the interpreter truncates where the GPU rounds
        # to nearest (about half of all float32 -> bfloat16 casts land one ulp low): it checks the
        # dtype plumbing; the device bench's bf16 parity at full size checks the rounding
        tol = 1e-5 if r["dtype"] == "torch.float32" else 5e-2
        assert r["err"] < tol, r


def test_custom_ops_have_consistent_fake_implementations() -> None:
    """What torch.compile traces with: the fake (meta) outputs match the real ones (opcheck), on the
    CPU path."""
    q = torch.randn(2, 6, 4, 16)
    kp, vp = torch.randn(2, 2, 20, 16), torch.randn(2, 2, 20, 16)
    ks, vs = torch.randn(2, 6, 2, 16), torch.randn(2, 6, 2, 16)
    mask = torch.zeros(2, 20)
    cos, sin = torch.randn(2, 6, 8), torch.randn(2, 6, 8)
    torch.library.opcheck(torch.ops.plug_vla.expert_attention, (q, kp, vp, mask, cos, sin, ks, vs))
    torch.library.opcheck(torch.ops.plug_vla.expert_attention, (q, kp, vp, mask, cos, sin, None, None))
    x, w = torch.randn(3, 5, 16), torch.randn(24, 16)
    nw, res = torch.rand(16) + 0.5, torch.randn(3, 5, 24)
    for args in ((False, None, 1e-6, None), (True, nw, 1e-6, None), (False, nw, 1e-5, res)):
        torch.library.opcheck(torch.ops.plug_vla.skinny_linear, (x, w, *args))
    assert K.skinny_linear(x, w, True).shape == (3, 5, 12)
    assert K.expert_attention(q, kp, vp, mask, cos, sin, ks, vs).shape == (2, 6, 64)


ENGINE_CHECK = r"""
import sys, tempfile
from pathlib import Path
import numpy as np, torch
sys.path.insert(0, "bench")
import g0tiny_common as C
C.STEPS = 2  # 2 denoising steps run every kernel the bench's 10 do, in a fifth of the interpreted time
from plug_vla.accel import kernels as K
from plug_vla.accel.smolvla import SmolVLAEngine
if sys.argv[2] == "split":  # what the interpreter runs is each list's first choice: split-K first
    K.MM_CONFIGS.insert(0, ("split", 32, 32, 4, False))
    K.ATTN_CONFIGS.insert(0, ("split", 32, 4))
work = Path(tempfile.mkdtemp(dir=sys.argv[1]))
cfg = C.tiny_cfg(work / "vlm")
lcfg, lr = C.build_lerobot(cfg, 32)
_, _, ours = C.save_and_import(lr, lcfg, cfg, work)
x = C.host_inputs(1, 32)[0]
noise = torch.randn(1, C.CHUNK, 32, generator=torch.Generator().manual_seed(0))
ref = SmolVLAEngine(ours, dtype=torch.float32)
fast = SmolVLAEngine(ours, dtype=torch.float32, expert_kernels="triton", llm_kernels=True)
a = ref.predict(C.engine_images(ref, x), x["state"], x["task"], noise=noise)
b = fast.predict(C.engine_images(fast, x), x["state"], x["task"], noise=noise)
left = sum(int(cnt.abs().sum()) for _, cnt in K._SPLIT.values())  # every count back at zero
print("RESULT", float(np.abs(a - b).max()), float(np.abs(a).max()), left, len(K._SPLIT))
"""


@pytest.mark.skipif(K.triton is None, reason="triton not installed")
@pytest.mark.parametrize("first", ["looped", "split"])
def test_engine_chunk_through_the_interpreted_kernels(tmp_path: Path, first: str) -> None:
    """The bench's tiny G0Tiny (2 joint + 2 cross expert layers, 32-step chunk, 2 of its 10 steps): the
    engine with ``expert_kernels="triton", llm_kernels=True`` running the Triton code gives the
    default engine's chunk,
    through the one-block kernels or the split-K ones (every product and attention split, ~200
    launches sharing the counts, all back at zero after the chunk)."""
    out = interpreted(ENGINE_CHECK, str(tmp_path), first)
    line = next(x for x in out.splitlines() if x.startswith("RESULT"))
    diff, scale, left, used = map(float, line.split()[1:])
    assert scale > 0.1 and diff < 1e-5 * scale, (diff, scale)
    assert left == 0 and used == (first == "split")
