"""``plug-vla import lerobot <lerobot_policy_dir> <out_policy_dir>``: convert another framework's policy."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

LEROBOT_HELP = """\
Convert a lerobot SmolVLA policy directory (what SmolVLAPolicy.save_pretrained writes, plus the
processor pipelines that hold its normalization statistics: policy_preprocessor.json and
policy_postprocessor.json with their *.safetensors) into a plug_vla policy directory.

The result is the smolvlm backbone (prefix: smolvla, the kept text layers, lerobot's resize with
padding) with the flow head (pattern: smolvla: the same Llama action expert attending layer-wise to
the VLM's keys and values) and a custom embodiment with the policy's cameras, observation.state and
action, normalized as lerobot normalizes them. It predicts the same action chunks for the same
inputs and noise, and loads anywhere a policy directory does (plug-vla eval / serve, fine-tuning).

The VLM's own config.json and tokenizer are not inside a lerobot policy directory: lerobot reads
them from the config's vlm_model_name. Pass that folder with --vlm unless vlm_model_name is
already a local folder (nothing is looked up in a hub or its cache).

example:
  plug-vla import lerobot outputs/train/smolvla/checkpoints/last/pretrained_model my_policy \\
      --vlm ~/models/SmolVLM2-500M-Video-Instruct
"""


def cmd_import_lerobot(args: argparse.Namespace) -> int:
    from plug_vla.importers.lerobot_smolvla import import_smolvla

    out = import_smolvla(args.src, args.out, vlm=args.vlm, overwrite=args.force)
    cfg = json.loads((Path(out) / "config.json").read_text())
    head, bb = cfg["head"], cfg["backbone"]
    print(
        f"wrote {out}: smolvlm backbone ({bb['layers']} text layers, {bb['image_size']} px cameras) + flow head "
        f"(pattern {head['pattern']}, {head['width']} wide, {head['depth']} layers, chunk {head['horizon']}, "
        f"{head['num_steps']} steps)"
    )
    return 0


def add_parser(sub: Any) -> None:
    s = sub.add_parser(
        "import",
        help="convert another framework's saved policy into a plug_vla policy directory",
        description="Convert another framework's saved policy into a plug_vla policy directory.",
    )
    fw = s.add_subparsers(dest="framework", metavar="FRAMEWORK", required=True)
    p = fw.add_parser(
        "lerobot",
        help="a lerobot SmolVLA policy directory",
        description=LEROBOT_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "src", help="lerobot policy directory (config.json, model.safetensors, policy_*processor*)"
    )
    p.add_argument("out", help="plug_vla policy directory to write")
    p.add_argument(
        "--vlm",
        default=None,
        help="local folder of the VLM (config.json + tokenizer) when vlm_model_name is not a local folder",
    )
    p.add_argument("--force", action="store_true", help="replace OUT if it exists")
    p.set_defaults(fn=cmd_import_lerobot)
