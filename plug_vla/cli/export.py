"""``plug-vla export <checkpoint> <out>``: a training checkpoint as a policy directory.

The directory holds what training's final ``<run>/policy/`` holds (weights, config with the recipe,
stats, schema, assets, manifest), so everything that takes a policy directory (eval, serve,
predict, ``init.policy``, ``VLAPolicy.from_dir``) takes it. The loading is
``plug_vla.compose.load``'s, the one eval, serve and predict use on a checkpoint too.
"""

from __future__ import annotations

import argparse
from typing import Any


def cmd_export(args: argparse.Namespace) -> int:
    from plug_vla.compose.load import export_policy, resolve_policy_path

    source = resolve_policy_path(args.checkpoint)
    if source.note:
        print(f"policy: {source.note}")
    out = export_policy(source, args.out)
    print(f"exported {source.path} -> {out}")
    return 0


def add_parser(sub: Any) -> None:
    s = sub.add_parser(
        "export",
        help="write a training checkpoint as a policy directory (what <run>/policy holds)",
        description="Export a checkpoint (<run>/checkpoints/stepN, a .ckpt file, or a run directory: its "
        "latest verified checkpoint when it has no final policy/) into a new policy directory.",
    )
    s.add_argument("checkpoint", help="a training checkpoint, or a run directory")
    s.add_argument("out", help="the policy directory to write (must not exist, or be empty)")
    s.set_defaults(fn=cmd_export)
