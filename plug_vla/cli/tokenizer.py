"""``plug-vla tokenizer fit <recipe>``: fit the FAST tokenizer on a recipe's dataset and report it.

Training fits the tokenizer by itself (``FastHead.fit`` before the first step); this command does
the same fit up front so its compression and round-trip error can be inspected, and writes a
folder that ``head.tokenizer=<folder>`` reuses instead of refitting. Only the data side of the
recipe is prepared: the dataset's vector columns and model-space statistics, never the backbone's
weights or the decoded camera frames.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np


def chunks_for_recipe(cfg: dict[str, Any]) -> tuple[Any, Any]:
    """(normalized action chunks (N, H, D), bound head config) of a resolved recipe's training split."""
    from plug_vla.compose.components import select
    from plug_vla.core.config import ConfigError, bind
    from plug_vla.core.registry import EMBODIMENTS, HEADS
    from plug_vla.data.datamodule import DataConfig, VLADataModule
    from plug_vla.training.train import normalized_action_chunks, preflight

    data_node = dict(cfg.get("data") or {})
    data_node["cache_decoded"] = False  # vector columns only: no frame is decoded
    data = bind(DataConfig, data_node, where="data")
    if not data.datasets:
        raise ConfigError("data.datasets: no dataset given (data.datasets=[{root: ..., repo_id: ...}])")
    emb_sel = select("embodiment", EMBODIMENTS, cfg.get("embodiment"))
    head_sel = select("head", HEADS, cfg.get("head"))
    horizon = int(getattr(head_sel.config, "horizon", 0) or cfg.get("horizon", 0))
    if horizon <= 0:
        raise ConfigError("tokenizer fit: the recipe's head declares no horizon")
    if data.horizon is None:
        data.horizon = horizon
    for spec in data.datasets:  # offline: a wrong root must fail here, not turn into a hub lookup
        if not (Path(spec.root) / "meta" / "info.json").is_file():
            raise FileNotFoundError(
                f"data.datasets: no LeRobot dataset at {spec.root} (meta/info.json missing)"
            )
    embodiment = emb_sel.cls(emb_sel.config)
    preflight(data, embodiment)
    dm = VLADataModule(data, embodiment)
    dm.setup()
    return normalized_action_chunks(embodiment, dm), head_sel


def fit_report(tok: Any, chunks: Any) -> dict[str, Any]:
    """Compression and round-trip error of ``tok`` on ``chunks`` (what the command prints)."""
    x = np.asarray(chunks, dtype=np.float64)
    ids, clipped = tok.encode(x)
    y, valid = tok.decode(ids)
    err = np.abs(y - x)
    stats = tok.compression(x)
    return {
        "chunks": int(x.shape[0]),
        "horizon": tok.horizon,
        "action_dim": tok.action_dim,
        "scale": tok.scale,
        "vocab_requested": tok.requested_vocab,
        "vocab_fitted": tok.vocab_size,
        "tokens_per_chunk": stats["tokens_per_chunk"],
        "max_tokens": stats["max_tokens"],
        "values_per_chunk": stats["values_per_chunk"],
        "compression_ratio": stats["ratio"],
        "clipped_values": int(clipped),
        "decoded_valid": float(valid.mean()),
        "max_abs_error": float(err.max()),
        "rms_error": float(np.sqrt((err**2).mean())),
        "error_bound": tok.error_bound(),
    }


def cmd_tokenizer_fit(args: argparse.Namespace) -> int:
    from plug_vla.compose.recipes import compose_recipe, resolve
    from plug_vla.heads.fast import FastHeadConfig
    from plug_vla.heads.fast_tokenizer import FastTokenizer

    cfg = resolve(compose_recipe(args.recipe, args.overrides))
    chunks, head_sel = chunks_for_recipe(cfg)
    fast = head_sel.config if isinstance(head_sel.config, FastHeadConfig) else FastHeadConfig()
    vocab = args.vocab_size or fast.vocab_size
    scale = args.scale or fast.scale
    _, h, d = chunks.shape
    tok = FastTokenizer(h, d, scale=scale, vocab_size=vocab, min_frequency=fast.min_frequency).fit(chunks)
    out = Path(
        args.out or Path("outputs") / "tokenizer" / str(cfg.get("recipe_name", "recipe")).replace("/", "-")
    )
    tok.save(out)
    report = fit_report(tok, chunks.numpy())
    (out / "report.json").write_text(json.dumps(report, indent=1))
    if head_sel.name != "fast":
        print(
            f"note: the recipe's head is {head_sel.name!r}; fitted for its horizon {h} (use with head=fast)"
        )
    print(
        f"FAST tokenizer: {report['chunks']} chunks ({h} x {d}), scale {scale:g}, vocab {report['vocab_fitted']} "
        f"(requested {vocab})\n"
        f"  tokens/chunk {report['tokens_per_chunk']:.2f} (max {report['max_tokens']:.0f}) for {h * d} values: "
        f"compression ratio {report['compression_ratio']:.2f}\n"
        f"  round trip: max |err| {report['max_abs_error']:.4f} (bound {report['error_bound']:.4f}), "
        f"RMS {report['rms_error']:.4f}, clipped values {report['clipped_values']}\n"
        f"wrote {out}  (train with: head=fast head.tokenizer={out})"
    )
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("tokenizer", help="action tokenizers (FAST): fit on a recipe's dataset")
    tsub = p.add_subparsers(dest="tokenizer_cmd", metavar="ACTION", required=True)
    f = tsub.add_parser("fit", help="fit FAST (DCT + BPE) on a recipe's normalized action chunks")
    f.add_argument("recipe", help="recipe name or path; its data, embodiment and head horizon are used")
    f.add_argument("overrides", nargs="*", help="recipe overrides, e.g. head=fast data.datasets=[...]")
    f.add_argument("--out", default=None, help="output folder (default outputs/tokenizer/<recipe>)")
    f.add_argument("--vocab-size", type=int, default=None, help="BPE vocabulary (default: head.vocab_size)")
    f.add_argument("--scale", type=float, default=None, help="DCT quantization scale (default: head.scale)")
    f.set_defaults(fn=cmd_tokenizer_fit)
