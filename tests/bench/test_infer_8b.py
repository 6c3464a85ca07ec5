"""bench/infer_8b.py (issue #9) on the CPU: the device bench's code path at tiny size, and its
full-size cases on the meta device. No timing is asserted: speed is measured on the device."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "bench" / "infer_8b.py"
# absent on the device machine: the bench path must not import them
ABSENT_ON_DEVICE = ("lerobot", "hydra", "timm", "mujoco", "wandb", "pinocchio")


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("infer_8b", SCRIPT)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["infer_8b"] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_tiny_run_end_to_end_without_training_only_packages(tmp_path: Path) -> None:
    code = (
        "import runpy, sys\n"
        f"for m in {ABSENT_ON_DEVICE!r}:\n"
        "    sys.modules[m] = None\n"
        f"sys.argv = [{str(SCRIPT)!r}, '--tiny', '--out', {str(tmp_path)!r}, '--profile', 'a:static-graph']\n"
        f"runpy.run_path({str(SCRIPT)!r}, run_name='__main__')\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    res = json.loads((tmp_path / "infer_8b.json").read_text())
    assert res["skipped"] == [], res["skipped"]
    items = {(it["case"], it["variant"], it.get("fast_tokens")): it for it in res["items"]}
    assert set(items) == {
        ("a", "eager", None),
        ("a", "graph", None),
        ("a", "static", None),
        ("a", "static-graph", None),
        ("b", "eager", 4),
        ("b", "eager", 8),
        ("c2b", "eager", None),
        ("c2b", "graph", None),
    }
    for (case, variant, n_tok), it in items.items():
        assert it["actions_finite"] and it["actions_shape"] == [8, 7]  # raw LIBERO actions, tiny H=8
        assert it["n"] >= 2 and it["prefix_tokens"] > it["image_tokens"] > 0
        assert set(it["ms"]) == {"pre", "vision", "prefix", "head", "post", "total"}
        assert all(np.isfinite(v["p50"]) and np.isfinite(v["p99"]) for v in it["ms"].values())
        assert it["bytes"]["total"] > 0 and it["floors"]["floor_ms"] > 0
        if variant == "eager":
            assert it["flops"] > 0
        elif variant.startswith("static"):  # batched per-image vision attention: float32 rounding at most
            assert it["max_abs_diff_vs_eager"] < 1e-5
        else:  # the same static-buffer plumbing as the CUDA graph, run without capture: same chunk
            assert it["max_abs_diff_vs_eager"] == 0.0
        if case == "b":  # EOS masked: every chunk decodes exactly the forced number of tokens
            assert it["generated_tokens"] == [n_tok]
    assert "published" in proc.stdout and "OpenVLA-OFT" in proc.stdout
    prof = Path(items[("a", "static-graph", None)]["profile"])  # host time per op, for the device run
    assert prof.is_file() and "by self host time" in prof.read_text()


def test_full_size_cases_on_meta(bench: ModuleType) -> None:
    s = bench.meta_summary(keys=("a", "c2b"))
    assert s["a"]["backbone_params"] == 8_767_123_696 and s["a"]["lm_layers"] == 36
    # Qwen3-VL-8B at batch 1: ~15 GB of bf16 weights per chunk, about 4.5 ms at 3.35 TB/s
    assert 4.0 < s["a"]["bw_floor_ms"] < 5.5
    assert s["a"]["bytes"]["vision"] < s["a"]["bytes"]["lm"]
    assert s["c2b"]["lm_layers"] == 12 and s["c2b"]["backbone_params"] < 2_127_532_032
    assert s["a"]["prefix_tokens"] > 2 * 49  # two 224 px cameras: 7 x 7 merged tokens each


def test_meta_build_then_to_empty_matches_a_direct_build(bench: ModuleType) -> None:
    emb = bench.make_embodiment(32)
    cfg = {"preset": "tiny", "image_size": 16, "config": {"tie_word_embeddings": True}}
    cpu = torch.device("cpu")
    direct = bench.build_backbone(cfg, emb, cpu, "cpu")
    torch.manual_seed(0)
    meta = bench.build_backbone(cfg, emb, cpu, "meta")
    assert not any(p.is_meta for p in meta.parameters())
    for (name, b), (_, ref) in zip(meta.named_buffers(), direct.named_buffers(), strict=True):
        assert torch.equal(b, ref), name  # RoPE inv_freq recomputed, not left uninitialised
    assert meta.lm_head.weight is meta.language_model.embed_tokens.weight  # ties survive to_empty
    params = dict(meta.named_parameters())
    q = params["vlm.model.language_model.layers.0.self_attn.q_proj.weight"]
    assert 0.015 < float(q.detach().std()) < 0.025  # transformers' normal(0, initializer_range=0.02)
    norm = params["vlm.model.language_model.norm.weight"]
    assert torch.equal(norm, torch.ones_like(norm))
    obs = emb.encode_env(
        {
            "observation.images.image": np.full((32, 32, 3), 7, np.uint8),
            "observation.images.wrist_image": np.full((32, 32, 3), 200, np.uint8),
            "observation.state": np.zeros(8, np.float32),
        },
        "pick up the bowl",
    )
    with torch.no_grad():
        f = meta.encode(obs)
    assert torch.isfinite(f.tokens).all() and f.tokens.std() > 0


def test_gqa_attention_flops_are_counted(bench: ModuleType) -> None:
    """transformers calls SDPA with fewer K/V heads than query heads (GQA); torch's own formula
    asserts on those shapes (the device run's eager items all failed there). Ours counts each query
    head against its shared K/V head, and runs inside FlopCounterMode on the CPU kernel too."""
    from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

    q, k = (1, 32, 130, 128), (1, 8, 130, 128)  # Qwen3-VL-8B's LLM: 32 query, 8 K/V heads
    with pytest.raises(AssertionError, match="incompatible"):
        sdpa_flop_count(q, k, k)
    assert bench.gqa_sdpa_flop(q, k, k) == 4 * 32 * 130 * 130 * 128
    assert bench.gqa_sdpa_flop((1, 8, 130, 128), k, k) == sdpa_flop_count((1, 8, 130, 128), k, k)
    mapping = bench.sdpa_flop_mapping()
    for name in ("_scaled_dot_product_flash_attention", "_scaled_dot_product_efficient_attention"):
        assert getattr(torch.ops.aten, name) in mapping  # the CUDA kernels
    qt, kt = torch.randn(2, 4, 10, 16), torch.randn(2, 2, 12, 16)
    fn = lambda: torch.nn.functional.scaled_dot_product_attention(qt, kt, kt, enable_gqa=True)  # noqa: E731
    assert bench.count_flops(fn) == 4 * 2 * 4 * 10 * 12 * 16
    with FlopCounterMode(display=False) as plain:  # torch's default does not count this CPU kernel
        fn()
    assert plain.get_total_flops() == 0


def test_flop_counting_failure_is_nan_not_an_error(bench: ModuleType) -> None:
    def boom() -> None:
        raise RuntimeError("counter broke")

    assert np.isnan(bench.count_flops(boom))
