"""Loopback round-trip latency of ``plug-vla serve`` against in-process ``predict_action``.

    .venv/bin/python bench/serve_latency.py [POLICY_DIR] [--n 200] [--threads 1]

Without POLICY_DIR a tiny registry policy (timm tiny + oft tiny, demo_arm at 32 px) is built. The server
runs as a real ``plug-vla serve`` subprocess; the client is RemotePolicy. Reported per call (median,
p90): in-process predict, round trip, the server's own infer_ms, and the difference (codec + socket +
event loop + worker hand-off).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def tiny_policy_dir(root: Path) -> Path:
    import torch

    from plug_vla.compose.build import build_policy

    torch.manual_seed(0)
    stats = {
        k: {"mean": [0.0] * d, "std": [1.0] * d, "min": [-1.0] * d, "max": [1.0] * d}
        for k, d in (("observation.state", 10), ("action", 4))
    }
    cfg = {
        "backbone": {"name": "timm", "preset": "tiny"},
        "head": {"name": "oft", "preset": "tiny", "horizon": 4},
        "embodiment": {"name": "demo_arm", "image_size": 32},
    }
    return build_policy(cfg, stats=stats).save_policy_dir(root / "tiny_policy")


def stats(xs: list[float]) -> str:
    a = np.asarray(xs)
    return f"median {np.median(a):7.2f} ms   p90 {np.percentile(a, 90):7.2f} ms"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("policy_dir", nargs="?")
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()

    import torch

    from plug_vla.compose.policy import VLAPolicy
    from plug_vla.serve.client import RemotePolicy

    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp())
    pdir = Path(args.policy_dir) if args.policy_dir else tiny_policy_dir(tmp)
    policy = VLAPolicy.from_dir(pdir)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "plug_vla.cli",
            "serve",
            str(pdir),
            "--port",
            "0",
            "--quiet",
            "--torch-threads",
            str(args.threads),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    while line and not line.startswith("server listening on"):
        line = proc.stdout.readline()
    url = "ws://" + line.split("server listening on ", 1)[1].split()[0]
    try:
        rng = np.random.default_rng(0)
        obs = {}
        for c in policy.embodiment.cameras():
            obs[c.key] = rng.integers(0, 256, (c.shape[1], c.shape[2], c.shape[0]), dtype=np.uint8)
        for k in policy.embodiment.state_keys():
            obs[k.key] = rng.normal(size=k.start + k.dim).astype(np.float32)
        local, rt, infer = [], [], []
        with RemotePolicy(url, embodiment=policy.embodiment) as remote:
            for _ in range(10):  # warm-up both sides
                remote.predict_action(obs, "pick up the red cube")
                policy.predict_action(obs, "pick up the red cube")
            for _ in range(args.n):
                t = time.perf_counter()
                policy.predict_action(obs, "pick up the red cube")
                local.append((time.perf_counter() - t) * 1000)
                t = time.perf_counter()
                remote.predict_action(obs, "pick up the red cube")
                rt.append((time.perf_counter() - t) * 1000)
                infer.append(remote.last_timing["infer_ms"])
        req = sum(v.nbytes for v in obs.values())
        print(
            f"policy {pdir.name}: {len(policy.embodiment.cameras())} cameras, request arrays {req} bytes, n={args.n}"
        )
        print(f"in-process predict_action   {stats(local)}")
        print(f"server infer_ms             {stats(infer)}")
        print(f"round trip (RemotePolicy)   {stats(rt)}")
        print(f"overhead (rt - infer)       {stats([a - b for a, b in zip(rt, infer, strict=True)])}")
    finally:
        proc.terminate()
        proc.wait(20)


if __name__ == "__main__":
    main()
