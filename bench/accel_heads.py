"""Eager vs the generic fast path, per head, on the smolvlm backbone: what ``accel:`` buys a user.

For each head (oft, fast, flow, gr00t) a policy is built from the repo's presets with random init
(no downloads): SmolVLM2-500M (``smolvlm2-500m-video-instruct``, 16 LLM layers as SmolVLA keeps,
SmolVLA's prefix) or ``tiny``, one camera (512 px real, 32 px tiny), 8-D state and actions. It times
``VLAPolicy.predict_action`` (numpy observation in, numpy actions out: what ``plug-vla serve`` runs)
with ``accel.mode=off`` and with each other mode asked for, applied by
``plug_vla.accel.generic.apply_accel`` exactly as the commands apply it, and checks that each mode's
chunk equals eager's for the same noise. Writes JSON and a markdown table.

On an H100 (the command bench/README.md gives):
    python bench/accel_heads.py --size real --device cuda --out bench/out/accel_heads
CPU smoke (tiny, no inductor):
    python bench/accel_heads.py --size tiny --device cpu --modes off,compile --backend aot_eager --iters 5
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

HEADS = ("oft", "fast", "flow", "gr00t")
STATE, ACTION = 8, 8

# real: the repo's full-size presets; tiny: the test presets (both random init)
SIZES: dict[str, dict[str, Any]] = {
    "real": {
        "image": 512,
        "backbone": {"preset": "smolvlm2-500m-video-instruct", "layers": 16, "image_size": 512},
        "heads": {
            "oft": {"preset": "base", "horizon": 50},
            "fast": {"preset": "pi0_fast"},  # decoded by the SmolVLM LLM (FAST ids in its vocabulary tail)
            "flow": {"preset": "smolvla"},  # lerobot SmolVLA's expert, horizon 50, 10 steps
            "gr00t": {"preset": "n1_5"},
        },
    },
    "tiny": {
        "image": 32,
        # a vocabulary large enough for the tiny FAST ids past the 128 reserved ones
        "backbone": {
            "preset": "tiny",
            "config": {"text_config": {"vocab_size": 1024}},
            "lm_reserved_tail": 128,
        },
        "heads": {
            "oft": {"preset": "tiny", "horizon": 8},
            "fast": {"preset": "tiny", "horizon": 8},
            "flow": {"preset": "tiny", "attend": "layer_kv", "pattern": "smolvla"},
            "gr00t": {"preset": "tiny"},
        },
    },
}


def stats(dim_state: int, dim_action: int) -> dict[str, dict[str, list[float]]]:
    """Plausible LeRobot-layout stats for the synthetic keys (mean/std/min/max/q01/q99/count)."""

    def one(d: int) -> dict[str, list[float]]:
        return {
            "mean": [0.0] * d,
            "std": [1.0] * d,
            "min": [-3.0] * d,
            "max": [3.0] * d,
            "q01": [-2.0] * d,
            "q99": [2.0] * d,
            "count": [1000],
        }

    return {"observation.state": one(dim_state), "action": one(dim_action)}


def recipe(size: str, head: str) -> dict[str, Any]:
    s = SIZES[size]
    px = s["image"]
    return {
        "backbone": {"name": "smolvlm", "prefix": "smolvla", **s["backbone"]},
        "head": {"name": head, **s["heads"][head]},
        "embodiment": {
            "name": "custom",
            "spec": {
                "name": "bench_one_camera",
                "cameras": [{"name": "front", "key": "observation.images.front", "shape": [3, px, px]}],
                "state": [{"key": "observation.state", "dim": STATE, "norm": "mean_std"}],
                "action": [{"key": "action", "dim": ACTION, "norm": "mean_std"}],
            },
        },
    }


def build(size: str, head: str, device: str) -> Any:
    from plug_vla.compose.build import build_policy

    torch.manual_seed(0)
    policy = build_policy(recipe(size, head), stats=stats(STATE, ACTION)).eval()
    if policy.head.needs_fit:  # FAST: a BPE over smooth random chunks (the timing does not depend on it)
        g = torch.Generator().manual_seed(1)
        h = policy.head.horizon
        t = torch.linspace(0, 1, h).view(1, h, 1)
        amp, ph = torch.rand(512, 1, ACTION, generator=g), torch.rand(512, 1, ACTION, generator=g) * 6
        policy.head.fit(amp * torch.sin(4 * t + ph))
    return policy.to(device)


def observation(policy: Any, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs: dict[str, np.ndarray] = {}
    for c in policy.embodiment.cameras():
        ch, h, w = c.shape
        obs[c.key] = rng.integers(0, 256, (h, w, ch), dtype=np.uint8)
    obs["observation.state"] = rng.normal(0, 0.5, STATE).astype(np.float32)
    return obs


def time_mode(policy: Any, obs: dict[str, np.ndarray], noise: torch.Tensor, warmup: int, iters: int) -> dict:
    """p50/p99 of predict_action after ``warmup`` calls (compilation and graph capture happen there)."""
    text = "pick up the red cube"
    t0 = time.perf_counter()
    first = policy.predict_action(obs, text, noise=noise)
    first_s = time.perf_counter() - t0
    for _ in range(max(warmup - 1, 0)):
        policy.predict_action(obs, text, noise=noise)
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        out = policy.predict_action(obs, text, noise=noise)  # numpy out: the device work is finished
        times.append(time.perf_counter() - t)
    ms = np.asarray(times) * 1e3
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "first_call_s": first_s,
        "chunk": out,
        "first_chunk": first,
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    from plug_vla.accel.config import AccelConfig
    from plug_vla.accel.generic import apply_accel

    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if modes[0] != "off":
        modes = ["off", *[m for m in modes if m != "off"]]  # eager is the reference of every ratio
    rows = []
    for head in args.heads.split(","):
        policy = build(args.size, head, args.device)
        obs = observation(policy)
        g = torch.Generator().manual_seed(7)
        noise = torch.randn(1, policy.head.horizon, policy.head.action_dim, generator=g).to(args.device)
        res: dict[str, Any] = {"head": head, "horizon": int(policy.head.horizon), "modes": {}}
        ref = None
        for mode in modes:
            cfg = AccelConfig(mode=mode, backend=args.backend)  # type: ignore[arg-type]
            report = apply_accel(policy, cfg, args.device)
            r = time_mode(policy, obs, noise, args.warmup, args.iters)
            chunk = r.pop("chunk")
            r.pop("first_chunk")
            if ref is None:
                ref = chunk
            r["max_abs_diff_vs_eager"] = float(np.abs(chunk - ref).max())
            r["resolved"] = report.resolved
            r["parts"] = {p.name: p.applied + (f" ({p.why})" if p.why else "") for p in report.parts}
            res["modes"][mode] = r
            print(f"{head:6s} {mode:8s} p50 {r['p50_ms']:9.2f} ms  p99 {r['p99_ms']:9.2f} ms  "
                  f"first {r['first_call_s']:7.2f} s  |d| {r['max_abs_diff_vs_eager']:.2e}", flush=True)  # fmt: skip
        base = res["modes"]["off"]["p50_ms"]
        for r in res["modes"].values():
            r["speedup_p50"] = base / r["p50_ms"] if r["p50_ms"] > 0 else float("nan")
        rows.append(res)
        del policy
        if args.device.startswith("cuda"):
            torch.cuda.empty_cache()
    dev = torch.cuda.get_device_name(0) if args.device.startswith("cuda") else platform.processor() or "cpu"
    return {
        "size": args.size,
        "device": args.device,
        "device_name": dev,
        "torch": torch.__version__,
        "backend": args.backend,
        "threads": torch.get_num_threads(),
        "warmup": args.warmup,
        "iters": args.iters,
        "rows": rows,
    }


def markdown(out: dict[str, Any]) -> str:
    modes = list(out["rows"][0]["modes"]) if out["rows"] else []
    cols = " | ".join(f"{m} p50 / p99 ms" for m in modes)
    lines = [
        f"{out['size']} smolvlm, {out['device_name']} ({out['device']}), torch {out['torch']}, "
        f"backend {out['backend']}, {out['iters']} timed calls after {out['warmup']}",
        "",
        f"| head | H | {cols} | " + " | ".join(f"{m}/off p50" for m in modes[1:]) + " | max abs diff |",
        "|---|---:|" + "---:|" * (len(modes) + len(modes[1:]) + 1),
    ]
    for r in out["rows"]:
        ms = r["modes"]
        cells = " | ".join(f"{ms[m]['p50_ms']:.2f} / {ms[m]['p99_ms']:.2f}" for m in modes)
        ratios = " | ".join(f"{ms[m]['speedup_p50']:.2f}x" for m in modes[1:])
        diff = max(ms[m]["max_abs_diff_vs_eager"] for m in modes)
        lines.append(f"| {r['head']} | {r['horizon']} | {cells} | {ratios} | {diff:.1e} |")
    lines.append("")
    for r in out["rows"]:
        for m in modes[1:]:
            parts = ", ".join(f"{k}: {v}" for k, v in r["modes"][m]["parts"].items())
            lines.append(f"- {r['head']} {m} -> {r['modes'][m]['resolved']}: {parts}")
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", choices=sorted(SIZES), default="real")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--heads", default=",".join(HEADS))
    p.add_argument("--modes", default="off,auto", help="accel modes timed (off, the reference, always first)")
    p.add_argument("--backend", default="inductor", choices=["inductor", "aot_eager", "eager"])
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default=None, help="write <out>.json and <out>.md")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    out = run(args)
    md = markdown(out)
    print(md)
    if args.out:
        path = Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.with_suffix(".json").write_text(json.dumps(out, indent=1))
        path.with_suffix(".md").write_text(md)
        print(f"wrote {path.with_suffix('.json')} and {path.with_suffix('.md')}")


if __name__ == "__main__":
    main()
