"""Several openpi-style clients at once against ``plug-vla serve``: does request batching pay (issue 22)?

    .venv/bin/python bench/serve_clients.py [POLICY_DIR] [--device cuda] [--clients 1 4] \\
        [--max-batch 1 8] [--requests 100] [--out outputs/bench/serve_clients]

For each ``--max-batch`` value one real ``plug-vla serve`` subprocess (``--quiet``) is started; against
it, for each ``--clients`` count, that many client *processes* (no shared GIL) each open one websocket,
read the metadata frame and then send one msgpack observation at a time, as openpi's
``WebsocketClientPolicy.infer`` does (the same frames; no openpi install needed). Every client sends
its own random observation at the policy's image size (or ``--image-size``, which the server resizes).
Warm-up requests run with all clients together (so batched shapes are warm too), then the timed ones.

Reported per (max_batch, clients): client-measured p50 / p99 latency of one chunk, aggregate chunks/s
(all clients' replies / wall time from the first timed send to the last reply) and the server's median
``infer_ms``. The issue's target: N clients with batching get >= 3x one client's chunks/s at <= 1.5x its
p50 (``targets`` in the JSON). Without POLICY_DIR the tiny registry policy of bench/serve_latency.py is
built (a CPU smoke test). Writes ``serve_clients.json`` and ``serve_clients.md`` in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def client_run(
    url: str, cid: int, warmup: int, requests: int, image_size: int | None, prompt: str, gates: Any, out: Any
) -> None:
    """One client process: connect, warm up with the others, then ``requests`` timed round trips."""
    from plug_vla.serve.client import open_websocket
    from plug_vla.serve.protocol import packb, unpackb

    ws = open_websocket(url, max_size=None, open_timeout=120)
    meta = unpackb(ws.recv(timeout=120))
    rng = np.random.default_rng(1000 + cid)
    obs: dict[str, Any] = {}
    for key, (c, h, w) in meta["image_shapes"].items():
        h, w = (image_size, image_size) if image_size else (h, w)
        obs[key] = rng.integers(0, 256, (h, w, c), dtype=np.uint8)  # HWC, as openpi's clients send
    for key, d in meta["state_dims"].items():
        obs[key] = rng.normal(0, 0.5, d).astype(np.float32)
    obs["prompt"] = prompt
    frame = packb(obs)

    def ask() -> dict[str, Any]:
        ws.send(frame)
        reply = ws.recv(timeout=300)
        if isinstance(reply, str):  # the server's text error frame
            raise RuntimeError(reply)
        return unpackb(reply)

    lat: list[float] = []
    infer: list[float] = []
    try:
        gates[0].wait()
        for _ in range(warmup):
            ask()
        gates[1].wait()
        t_start = time.monotonic()
        for _ in range(requests):
            t = time.monotonic()
            r = ask()
            lat.append((time.monotonic() - t) * 1000)
            infer.append(float(r["server_timing"]["infer_ms"]))
        t_end = time.monotonic()
        out.put({"cid": cid, "lat": lat, "infer": infer, "start": t_start, "end": t_end})
    except Exception as e:  # reported, not hung on: the parent waits for one message per client
        out.put({"cid": cid, "error": f"{type(e).__name__}: {e}"})
    finally:
        ws.close()


def run_clients(url: str, n: int, args: argparse.Namespace) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    gates = (ctx.Barrier(n), ctx.Barrier(n))
    out = ctx.Queue()
    procs = [
        ctx.Process(
            target=client_run,
            args=(url, i, args.warmup, args.requests, args.image_size, args.prompt, gates, out),
        )
        for i in range(n)
    ]
    for p in procs:
        p.start()
    res = [out.get(timeout=1800) for _ in procs]
    for p in procs:
        p.join(60)
    errors = [r["error"] for r in res if "error" in r]
    if errors:
        raise RuntimeError(f"{len(errors)} of {n} clients failed: {errors[0]}")
    lat = np.concatenate([r["lat"] for r in res])
    wall = max(r["end"] for r in res) - min(r["start"] for r in res)
    return {
        "clients": n,
        "requests": int(lat.size),
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "chunks_per_s": float(lat.size / wall),
        "server_infer_p50_ms": float(np.median(np.concatenate([r["infer"] for r in res]))),
        "wall_s": float(wall),
    }


def start_server(policy_dir: Path, args: argparse.Namespace, max_batch: int) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "plug_vla.cli", "serve", str(policy_dir), "--port", "0", "--quiet",
           "--device", args.device, "--max-batch", str(max_batch)]  # fmt: skip
    if args.batch_wait_ms is not None:
        cmd += ["--batch-wait-ms", str(args.batch_wait_ms)]
    if args.torch_threads:
        cmd += ["--torch-threads", str(args.torch_threads)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    while line and not line.startswith("server listening on"):
        line = proc.stdout.readline()
    if not line:
        proc.wait(30)
        raise RuntimeError(f"plug-vla serve exited ({proc.returncode}) before listening: {' '.join(cmd)}")
    return proc, "ws://" + line.split("server listening on ", 1)[1].split()[0]


def targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per batching server: N clients' chunks/s and p50 against its own 1-client run (the issue's bar)."""
    out = []
    for mb in sorted({r["max_batch"] for r in rows}):
        one = next((r for r in rows if r["max_batch"] == mb and r["clients"] == 1), None)
        if one is None:
            continue
        for r in rows:
            if r["max_batch"] == mb and r["clients"] > 1:
                tput = r["chunks_per_s"] / one["chunks_per_s"]
                p50 = r["p50_ms"] / one["p50_ms"]
                out.append({"max_batch": mb, "clients": r["clients"], "throughput_x": tput, "p50_x": p50,
                            "meets_3x_at_1.5x_p50": bool(tput >= 3.0 and p50 <= 1.5)})  # fmt: skip
    return out


def markdown(result: dict[str, Any]) -> str:
    lines = [
        f"policy `{result['policy']}` on `{result['device']}` ({result['host']}), {result['requests']} timed "
        f"requests per client after {result['warmup']} warm-up, batch wait "
        f"{result['batch_wait_ms'] if result['batch_wait_ms'] is not None else 'default'} ms",
        "",
        "| --max-batch | clients | p50 ms | p99 ms | chunks/s (all clients) | server infer p50 ms |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['max_batch']} | {r['clients']} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | "
            f"{r['chunks_per_s']:.1f} | {r['server_infer_p50_ms']:.1f} |"
        )
    lines += ["", "| --max-batch | clients | chunks/s vs 1 client | p50 vs 1 client | >= 3x at <= 1.5x p50 |",
              "|---:|---:|---:|---:|---|"]  # fmt: skip
    for t in result["targets"]:
        lines.append(
            f"| {t['max_batch']} | {t['clients']} | {t['throughput_x']:.2f}x | {t['p50_x']:.2f}x | "
            f"{'yes' if t['meets_3x_at_1.5x_p50'] else 'no'} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("policy_dir", nargs="?", help="policy directory (default: build the tiny CPU policy)")
    ap.add_argument("--device", default="cpu", help="the server's torch device (cpu, cuda, cuda:1)")
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--max-batch", type=int, nargs="+", default=[1, 8], help="one server per value")
    ap.add_argument("--batch-wait-ms", type=float, default=None, help="default: the server's own")
    ap.add_argument("--requests", type=int, default=100, help="timed requests per client")
    ap.add_argument("--warmup", type=int, default=5, help="untimed requests per client, all clients at once")
    ap.add_argument("--image-size", type=int, default=None, help="send H = W images (the server resizes)")
    ap.add_argument("--prompt", default="pick up the red cube")
    ap.add_argument("--torch-threads", type=int, default=None, help="the server's torch threads")
    ap.add_argument("--out", default="outputs/bench/serve_clients")
    args = ap.parse_args()

    if args.policy_dir:
        pdir = Path(args.policy_dir)
    else:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from serve_latency import tiny_policy_dir

        pdir = tiny_policy_dir(Path(tempfile.mkdtemp()))
    rows = []
    for mb in args.max_batch:
        proc, url = start_server(pdir, args, mb)
        try:
            for n in args.clients:
                r = {"max_batch": mb, **run_clients(url, n, args)}
                print(
                    f"max_batch {mb:2d}  clients {n:2d}: p50 {r['p50_ms']:8.2f} ms  p99 {r['p99_ms']:8.2f} ms  "
                    f"{r['chunks_per_s']:8.1f} chunks/s  (server infer p50 {r['server_infer_p50_ms']:.1f} ms)",
                    flush=True,
                )
                rows.append(r)
        finally:
            proc.terminate()
            proc.wait(30)
    device = args.device
    if device.startswith("cuda"):
        import torch

        device = f"{device} ({torch.cuda.get_device_name(torch.device(device))})"
    result = {
        "policy": str(pdir),
        "device": device,
        "host": f"{platform.node()}, {mp.cpu_count()} CPUs",
        "requests": args.requests,
        "warmup": args.warmup,
        "batch_wait_ms": args.batch_wait_ms,
        "image_size": args.image_size,
        "rows": rows,
        "targets": targets(rows),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "serve_clients.json").write_text(json.dumps(result, indent=1))
    md = markdown(result)
    (out / "serve_clients.md").write_text(md)
    print(md)
    print(f"wrote {out / 'serve_clients.json'} and {out / 'serve_clients.md'}")


if __name__ == "__main__":
    main()
