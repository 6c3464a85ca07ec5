"""``plug-vla data inspect | validate | stats <dataset>``: the dataset preflight on the command line.

``validate`` exits 1 when it finds problems (each naming its key and episodes), so a script can
stop before training; ``plug-vla train`` runs the same checks itself and refuses to start.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any


def _embodiment(args: argparse.Namespace) -> Any:
    """``--embodiment NAME [key=value ...]``: a registered embodiment with a typed config."""
    if not args.embodiment:
        if args.overrides:
            from plug_vla.core.config import ConfigError

            raise ConfigError("embodiment config overrides given without --embodiment NAME")
        return None
    from plug_vla.cli.main import _kv
    from plug_vla.compose.components import select
    from plug_vla.core.registry import EMBODIMENTS

    name, *inline = args.embodiment  # --embodiment NAME k=v ... (docs/data.md) or k=v after the root
    sel = select("embodiment", EMBODIMENTS, {"name": name, **_kv([*inline, *args.overrides])})
    return sel.cls(sel.config)


def cmd_inspect(args: argparse.Namespace) -> int:
    from plug_vla.data.validate import inspect

    print(inspect(args.root, args.repo_id))
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    from plug_vla.data.validate import errors, validate

    emb = _embodiment(args)
    problems = validate(
        args.root, args.repo_id, embodiment=emb, tolerance_s=args.tolerance_s, media=args.media
    )
    for p in problems:
        print(p)
    what = f" for embodiment {emb.name}" if emb is not None else ""
    n_err, n_warn = len(errors(problems)), len(problems) - len(errors(problems))
    if n_err or (n_warn and args.strict):
        print(f"{n_err} problem(s), {n_warn} warning(s) in {args.root}{what}", file=sys.stderr)
        return 1
    if n_warn:
        print(f"{args.root}: no problems, {n_warn} warning(s){what} (--strict fails on them)")
        return 0
    print(f"{args.root}: no problems{what}")
    return 0


def cmd_stats(args: argparse.Namespace) -> int:
    from plug_vla.data.validate import stats

    print(
        stats(args.root, args.repo_id, embodiment=_embodiment(args), horizon=args.horizon, as_json=args.json)
    )
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("data", help="datasets: inspect | validate | stats | view <dataset>")
    dsub = p.add_subparsers(dest="data_cmd", metavar="ACTION", required=True)
    for name, fn, text in (
        ("inspect", cmd_inspect, "format, fps, sizes, features with shapes and codecs, tasks"),
        ("validate", cmd_validate, "every problem with its key and episodes; exit 1 if any"),
        ("stats", cmd_stats, "meta/stats.json, or with --embodiment the model-space stats training uses"),
    ):
        s = dsub.add_parser(name, help=text)
        s.add_argument("root", help="the dataset folder (meta/info.json inside)")
        s.add_argument("--repo-id", default=None)
        if name != "inspect":
            s.add_argument(
                "--embodiment",
                nargs="+",
                default=None,
                metavar=("NAME", "KEY=VALUE"),
                help="check against / normalize like this embodiment, with its config after the name",
            )
            s.add_argument(
                "overrides", nargs="*", help="embodiment config, e.g. image_shapes={front: [3,64,64]}"
            )
        if name == "validate":
            s.add_argument("--tolerance-s", type=float, default=1e-4, help="timestamp drift tolerance")
            s.add_argument(
                "--media",
                choices=("full", "probe", "none"),
                default="full",
                help="full: decode every video frame (decode errors, frozen camera, camera lag); "
                "probe: first and last frame of each episode (what train checks); none: no video",
            )
            s.add_argument("--strict", action="store_true", help="exit 1 on warnings too")
        if name == "stats":
            s.add_argument(
                "--horizon", type=int, default=None, help="action chunk length for the model stats"
            )
            s.add_argument("--json", action="store_true")
        s.set_defaults(fn=fn)
    from plug_vla.data.view import add_view_parser

    add_view_parser(dsub)
