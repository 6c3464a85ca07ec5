"""``plug-vla serve <policy_dir>``: serve a policy directory over the openpi websocket protocol."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
import sys
from typing import Any

API_KEY_ENV = "PLUG_VLA_API_KEY"


def _aliases(items: list[str]) -> dict[str, str]:
    from plug_vla.core.config import ConfigError

    out = {}
    for it in items:
        wire, eq, key = it.partition("=")
        if not eq or not wire or not key:
            raise ConfigError(
                f"--alias {it!r}: expected WIRE_KEY=DATASET_KEY (e.g. observation/image=observation.images.image)"
            )
        out[wire] = key
    return out


def _at_least(low: float, kind: type) -> Any:
    """argparse type: a number of ``kind`` >= ``low`` (a bad --max-batch fails before the model loads)."""

    def parse(text: str) -> Any:
        v = kind(text)
        if v < low:
            raise argparse.ArgumentTypeError(f"{text}: must be >= {low}")
        return v

    return parse


def cmd_serve(args: argparse.Namespace) -> int:
    from plug_vla.compose.load import load_policy, resolve_policy_path
    from plug_vla.serve.protocol import Limits
    from plug_vla.serve.safety_hook import load_safety
    from plug_vla.serve.server import PolicyServer, ServerConfig

    if args.torch_threads:
        import torch

        torch.set_num_threads(args.torch_threads)
    from plug_vla.accel.config import accel_config, parse_overrides
    from plug_vla.accel.generic import accelerate

    accel = parse_overrides(args.accel)
    accel_config(None, accel)  # a bad --accel fails before the model loads
    source = resolve_policy_path(args.policy_dir)  # a policy directory, checkpoint or run directory
    if source.note:
        print(f"policy: {source.note}", flush=True)
    policy = load_policy(source, map_location=args.device)
    policy.to(args.device)
    accelerate(policy, accel, args.device)  # the recipe's accel: section with --accel on top
    limits = Limits(max_frame_bytes=int(args.max_frame_mb * 2**20))
    cfg = ServerConfig(
        host=args.host, port=args.port, api_key=args.api_key or os.environ.get(API_KEY_ENV) or None,
        aliases=_aliases(args.alias), default_aliases=not args.no_default_aliases,
        default_prompt=args.default_prompt, error_format=args.error_format, limits=limits,
        torch_threads=args.torch_threads, log_requests=not args.quiet,
        wire=args.wire, unnorm_key=args.unnorm_key, ckpt_path=str(source.path.resolve()),
        max_batch=args.max_batch, batch_wait_ms=args.batch_wait_ms,
    )  # fmt: skip
    from plug_vla.heads.chunking import ChunkExecution
    from plug_vla.serve.chunk_hook import chunk_factory

    chunking = ChunkExecution.from_cli(args.chunking)
    filters = chunk_factory(chunking, int(policy.head.horizon), load_safety(args.safety, policy), policy)
    server = PolicyServer(policy, cfg, safety_factory=filters)
    if args.host not in ("127.0.0.1", "localhost", "::1") and not cfg.api_key:
        print(
            f"warning: serving on {args.host} without an API key: anyone who reaches this port can drive "
            "the policy (set --api-key or $PLUG_VLA_API_KEY)",
            file=sys.stderr,
        )
    logging.getLogger("plug_vla.serve").setLevel(logging.WARNING if args.quiet else logging.INFO)

    def ready(host: str, port: int) -> None:
        auth = " (API key required)" if cfg.api_key else ""
        print(f"server listening on {host}:{port}{auth}", flush=True)
        if chunking is not None:
            print(f"  each reply: {chunking.describe(int(policy.head.horizon))} (--chunking)", flush=True)
        print(
            f"  embodiment {server.metadata['embodiment']}, horizon {server.metadata['horizon']}, "
            f"action dim {server.metadata['action_dim']}, health check http://{host}:{port}/healthz",
            flush=True,
        )

    async def main() -> None:
        task = asyncio.current_task()
        loop = asyncio.get_running_loop()
        assert task is not None
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, task.cancel)
        await server.serve_forever(ready)

    try:
        asyncio.run(main())
    except asyncio.CancelledError:
        pass
    except OSError as e:  # the port is taken, the address is not local, ...
        print(f"error: cannot listen on {args.host}:{args.port}: {e}", file=sys.stderr)
        return 2
    print("server stopped", file=sys.stderr)
    return 0


def add_parser(sub: Any) -> None:
    s = sub.add_parser(
        "serve", help="serve a policy directory over websockets (openpi's msgpack-numpy protocol)",
        description="Serve a policy directory. Requests: msgpack observation dicts (dataset keys or aliases "
                    "such as openpi's observation/image) plus 'prompt'; replies: {'actions': (H, D)}. "
                    "GET /healthz answers 200 on the same port.",
    )  # fmt: skip
    s.add_argument(
        "policy_dir",
        metavar="POLICY",
        help="a policy directory, a training checkpoint (<run>/checkpoints/stepN) or a run directory "
        "(its final policy/, else its latest verified checkpoint)",
    )
    s.add_argument("--host", default="127.0.0.1", help="interface to bind (default loopback only)")
    s.add_argument("--port", type=int, default=8000, help="TCP port (0: any free port, printed when ready)")
    s.add_argument(
        "--api-key",
        default=None,
        help=f"require 'Authorization: Api-Key <key>' (default: ${API_KEY_ENV} if set)",
    )
    s.add_argument(
        "--alias",
        action="append",
        default=[],
        metavar="WIRE=DATASET_KEY",
        help="accept WIRE as the dataset key (repeatable; added to the embodiment's openpi aliases)",
    )
    s.add_argument("--no-default-aliases", action="store_true", help="accept only dataset keys and --alias")
    s.add_argument(
        "--safety",
        default=None,
        metavar="CONFIG",
        help="apply plug_vla.serve.safety's SafetyFilter to every chunk (one per connection): a YAML/JSON file "
        "of SafetyConfig fields plus optional fk: panda and executed_steps: K (the client's replan "
        "interval), or 'default'",
    )
    from plug_vla.heads.chunking import CLI_HELP

    s.add_argument(
        "--chunking",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=CLI_HELP + ". With it, each connection's replies are stitched by plug_vla.serve.chunk_hook: "
        "every reply holds the `execute` actions to run next (the client runs them all, then asks again); "
        "without it, every reply is the whole chunk. mode=rtc is refused (it needs the head in process)",
    )
    s.add_argument(
        "--accel",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="the fast path (plug_vla.accel.config.AccelConfig), over the recipe's accel: section: "
        "mode=auto|off|compile|graph (auto: graph/compile on CUDA, off on the CPU), kernels=auto|triton|torch, "
        "backend=inductor|aot_eager|eager, skip=[head.denoise_step]; what applied is printed at start",
    )
    s.add_argument("--default-prompt", default=None, help="instruction used when a request sends none")
    s.add_argument(
        "--error-format",
        choices=["auto", "text", "msgpack"],
        default="auto",
        help="error replies: text frames (what openpi's client raises on), msgpack dicts, or auto: "
        "msgpack when the client asks for it (X-Plug-VLA-Errors: msgpack), else text",
    )
    s.add_argument(
        "--wire",
        choices=["auto", "openpi", "starvla"],
        default="auto",
        help="message formats answered: auto (openpi observations and StarVLA's {'examples': [...]} "
        "requests, told apart per request), openpi only, or starvla only (StarVLA's metadata names, "
        "every reply and error in its form); see plug_vla/serve/starvla.py",
    )
    s.add_argument(
        "--unnorm-key",
        default=None,
        help="the statistics name StarVLA clients select (default: the embodiment's registry name)",
    )
    s.add_argument("--max-frame-mb", type=float, default=32.0, help="largest request frame answered (MiB)")
    s.add_argument("--device", default="cpu", help="torch device of the policy (cpu, cuda, cuda:1)")
    s.add_argument("--torch-threads", type=int, default=None, help="torch intra-op threads")
    s.add_argument(
        "--max-batch",
        type=_at_least(1, int),
        default=8,
        metavar="N",
        help="requests of different connections waiting at the same time run as one forward pass of up "
        "to N (each still gets the chunk it would get alone); 1: one request at a time",
    )
    s.add_argument(
        "--batch-wait-ms",
        type=_at_least(0, float),
        default=2.0,
        metavar="MS",
        help="how long a request waits for other open connections' requests to join its batch (never "
        "when all of them are already queued); 0: batch only what is already queued",
    )
    s.add_argument("--quiet", action="store_true", help="no per-request timing log")
    s.set_defaults(fn=cmd_serve)
