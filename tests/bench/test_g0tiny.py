"""bench/g0tiny_infer.py and bench/g0tiny_train.py (issues #8, #10) on the CPU at tiny size: the device
benches' code paths end to end (lerobot's SmolVLA built, saved, imported; parity; each variant runs).
No timing is asserted: speed is measured on the device."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def run(script: str, tmp_path: Path, *args: str) -> dict:
    proc = subprocess.run(
        [sys.executable, str(REPO / "bench" / script), "--tiny", "--out", str(tmp_path), *args],
        cwd=tmp_path, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads((tmp_path / script.replace(".py", ".json")).read_text())


def test_infer_tiny(tmp_path: Path) -> None:
    res = run(
        "g0tiny_infer.py",
        tmp_path,
        "--warmup",
        "0",
        "--iters",
        "2",
        "--variants",
        "policy,eager,stage,stage_math",
    )
    par = res["parity"]
    assert par["pass"]
    assert max(par["engine_fp32_vs_lerobot_fp32"] + par["policy_fp32_vs_lerobot_fp32"]) < 1e-5
    # each engine kind's own chunk is checked before it is timed
    assert set(par["kinds_vs_lerobot_fp32"]) == {"stage", "stage_math"}
    assert max(max(v) for v in par["kinds_vs_lerobot_fp32"].values()) < 1e-5
    names = [r["name"] for r in res["runs"]]
    assert names == [
        "lerobot_fp32", "ours_policy_modules_fp32", "ours_engine_eager", "ours_engine_stage", "ours_engine_stage_math",
    ]  # fmt: skip
    for r in res["runs"]:
        assert r["host_ms"]["n"] == 2 and math.isfinite(r["host_ms"]["p50"])
    assert {"vision_ms", "prefix_ms", "step_ms"} <= set(res["runs"][0])
    c = res["config"]["counts"]
    assert (c["joint"], c["cross"], c["horizon"], c["steps"]) == (2, 2, 32, 10)
    assert res["floors"]["flops"]["total"] > 0 and res["floors"]["bytes"]["total"] > 0


def test_train_tiny(tmp_path: Path) -> None:
    res = run("g0tiny_train.py", tmp_path, "--warmup", "0", "--iters", "1", "--no-baseline-full",
              "--ours", "eager:vision+llm;graph:vision+llm@stage")  # fmt: skip
    assert res["loss_parity"]["rel"] < 1e-5
    rows = {(r["name"], r["mode"]): r for r in res["runs"]}
    assert set(rows) == {("lerobot", "expert")} | {
        (n, m) for n in ("ours_eager", "ours_graph@stage") for m in ("expert", "full")
    }
    assert rows[("lerobot", "expert")]["trainable"] == rows[("ours_eager", "expert")]["trainable"]
    assert rows[("ours_eager", "full")]["trainable"] > rows[("ours_eager", "expert")]["trainable"]
    for r in rows.values():
        assert r["samples_per_s"] > 0 and math.isfinite(r["mfu_798"])
    assert rows[("ours_eager", "expert")]["loader"]["samples_per_s"] > 0
    assert 0.0 <= rows[("ours_graph@stage", "expert")]["data_wait_fraction"] <= 1.0
    # the graph-vs-eager trajectory check ran per mode; on the CPU both paths are the eager step, so
    # they must agree exactly, and the steps must have moved the weights (else the check says nothing)
    chk = res["graph_vs_eager"]
    assert set(chk) == {f"ours_graph@stage {m} B=2" for m in ("expert", "full")}, chk
    for c in chk.values():
        assert c["steps"] == 4 and len(c["loss_graph"]) == 4
        assert c["loss_max_rel"] == 0.0 and c["weights_diff_rel_to_update"] == 0.0
        assert c["update_norm_eager"] > 0


def test_host_split_follows_predict(tmp_path: Path) -> None:
    """The graphed variants' host breakdown, run on the CPU with the two chunk parts called directly
    in place of their CUDA graphs: every step timed, and the chunk it leaves is ``predict``'s."""
    from types import SimpleNamespace

    import numpy as np
    import torch

    sys.path.insert(0, str(REPO / "bench"))
    import g0tiny_common as C
    import g0tiny_infer as I

    from plug_vla.accel.smolvla import ChunkGraphs, SmolVLAEngine

    cfg = C.tiny_cfg(tmp_path / "vlm")
    lcfg, lr = C.build_lerobot(cfg, 32)
    _, _, ours = C.save_and_import(lr, lcfg, cfg, tmp_path)
    e = SmolVLAEngine(ours, dtype=torch.float32)
    x = C.host_inputs(1, e.size[0])[0]
    e.stage(C.engine_images(e, x), x["state"], x["task"])
    e.graph = ChunkGraphs(SimpleNamespace(replay=e.run_vision), SimpleNamespace(replay=e.run_rest))
    split = I.host_split(e, n=3)
    assert set(split) == {
        f"host_{k}_ms" for k in ("frames", "launch_vision", "stage_rest", "launch_rest", "wait")
    }
    assert all(v >= 0 for v in split.values())
    noise = torch.randn(1, C.CHUNK, 32)
    a = e.predict(C.engine_images(e, x), x["state"], x["task"], noise=noise)
    e.graph = None
    np.testing.assert_array_equal(e.predict(C.engine_images(e, x), x["state"], x["task"], noise=noise), a)
