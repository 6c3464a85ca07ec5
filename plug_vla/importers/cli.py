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


GALAXEA_HELP = """\
Convert a GalaxeaVLA G0Tiny checkpoint directory (what GalaxeaVLA 55d09c8 saves: model.pt,
dataset_stats.json, config.yaml, ema_model.pt when EMA was on; G0Tiny_260120 is one) into a
plug_vla policy directory.

The result is the smolvlm backbone (prefix: g0tiny: G0Tiny's prompt with image special tokens,
soft-capped bidirectional VLM attention, positions 1..N, plain resize) with the flow head (pattern:
g0tiny: the joint proprio/action expert over every VLM layer, flow from noise at t = 0 to actions at
t = 1 in 10 Euler steps) and the r1pro_eef_torso embodiment with convention g0tiny (6D as the first
two rows of R, GalaxeaVLA's q01/q99 normalizer with stepwise action stats, 0/100 action grippers),
normalized with the checkpoint's own dataset_stats.json. It predicts the same action chunks for the
same inputs and noise, and loads anywhere a policy directory does (plug-vla eval / serve / predict,
and as the start of a fine-tune, which keeps these statistics as G0Tiny's use_pretrained_norm_stats).

SmolVLM2's tokenizer is not inside the checkpoint: pass its folder with --tokenizer unless the
config.yaml's tokenizer path is already a local folder (nothing is looked up in a hub).

example:
  plug-vla import galaxea playground/Pretrained_models/G0Tiny_260120 runs/g0tiny_imported \\
      --tokenizer playground/Pretrained_models/SmolVLM2-500M-Video-Instruct
"""


def _camera_shapes(items: list[str] | None) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for item in items or []:
        name, _, dims = item.partition("=")
        try:
            shape = [int(v) for v in dims.split(",")]
        except ValueError:
            shape = []
        if not name or len(shape) != 3:
            raise SystemExit(f"--camera-shape {item!r}: expected NAME=C,H,W (e.g. head_rgb=3,360,640)")
        out[name] = shape
    return out


def cmd_import_galaxea(args: argparse.Namespace) -> int:
    from plug_vla.importers.galaxea import import_galaxea

    out = import_galaxea(
        args.src,
        args.out,
        tokenizer=args.tokenizer,
        weights=args.weights,
        camera_shapes=_camera_shapes(args.camera_shape),
        overwrite=args.force,
    )
    cfg = json.loads((Path(out) / "config.json").read_text())
    head, src = cfg["head"], cfg.get("imported_from", {})
    print(
        f"wrote {out}: G0Tiny ({src.get('weights', 'model.pt')}) as smolvlm (prefix g0tiny) + flow head (pattern "
        f"{head['pattern']}, {head['width']} wide, {head['depth']} layers, chunk {head['horizon']}, "
        f"{head['num_steps']} steps) + r1pro_eef_torso (convention g0tiny)"
    )
    return 0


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


STARVLA_HELP = """\
Convert a StarVLA QwenOFT run (Embodied-R1.5-VLA-LIBERO is one) into a plug_vla policy directory.

SRC is the run directory (config.yaml, dataset_statistics.json, checkpoints/steps_<N>_pytorch_model.pt
or steps_<N>_model.safetensors, or final_model/) or one checkpoint file; as StarVLA's loader, the
config and statistics are read two folders up from the checkpoint (the highest step is taken).

The result is the qwen3_vl backbone in its in-prompt action-token mode (StarVLA's prompt suffix,
CoT template, left padding, final-norm gather at the placeholder tokens, its 224 -> 256 px image
path) with the starvla_oft head (StarVLA's MLP-ResNet, tensor for tensor) and the libero_franka
embodiment (actions 0-5 min_max, gripper raw in the IPEC 1 open / 0 close convention, no state).
It predicts the same action chunks and loads anywhere a policy directory does (plug-vla eval,
serve, predict, and train as a fine-tuning start).

The base VLM named in config.yaml (framework.qwenvl.base_vlm) must be a local folder: only its
config.json, tokenizer and processor files are read (no weights). A relative path is looked up
from the working directory (StarVLA runs from its repo root), then beside the run; --base-vlm
overrides it.

example:
  plug-vla import starvla playground/Checkpoints/Embodied-R1.5-VLA-LIBERO er15_libero \\
      --base-vlm playground/Pretrained_models/Qwen3-VL-8B-Instruct
  plug-vla eval er15_libero sim=libero
"""


def cmd_import_starvla(args: argparse.Namespace) -> int:
    from plug_vla.importers.starvla import import_starvla

    out = import_starvla(
        args.src, args.out, base_vlm=args.base_vlm, unnorm_key=args.unnorm_key, overwrite=args.force
    )
    cfg = json.loads((Path(out) / "config.json").read_text())
    bb, head = cfg["backbone"], cfg["head"]
    src = cfg["recipe"]["imported_from"]
    print(
        f"wrote {out}: qwen3_vl backbone ({bb['action_tokens']} in-prompt action tokens, "
        f"{bb['image_size'][0]} px cameras after {bb['host_resize'][0]} px) + starvla_oft head "
        f"(chunk {head['horizon']}); from {src['checkpoint']} (statistics {src['unnorm_key']!r})"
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
    g = fw.add_parser(
        "galaxea",
        help="a GalaxeaVLA G0Tiny checkpoint directory",
        description=GALAXEA_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    g.add_argument("src", help="G0Tiny checkpoint directory (model.pt, dataset_stats.json, config.yaml)")
    g.add_argument("out", help="plug_vla policy directory to write")
    g.add_argument("--tokenizer", default=None, help="local folder of SmolVLM2's tokenizer files")
    g.add_argument(
        "--weights",
        choices=("auto", "model", "ema"),
        default="auto",
        help="model.pt or ema_model.pt (auto: model.pt, as GalaxeaVLA's loader; says so when EMA exists)",
    )
    g.add_argument(
        "--camera-shape",
        action="append",
        metavar="NAME=C,H,W",
        help="a camera's frame shape when it differs from the R1 Pro's (head_rgb 3,360,640; wrists 3,480,640)",
    )
    g.add_argument("--force", action="store_true", help="replace OUT if it exists")
    g.set_defaults(fn=cmd_import_galaxea)
    p = fw.add_parser(
        "starvla",
        help="a StarVLA QwenOFT run directory or checkpoint (Embodied-R1.5-VLA-LIBERO)",
        description=STARVLA_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("src", help="StarVLA run directory, or a checkpoint file (.pt / .safetensors) inside one")
    p.add_argument("out", help="plug_vla policy directory to write")
    p.add_argument(
        "--base-vlm",
        default=None,
        help="local base-VLM folder (config.json + tokenizer) instead of config.yaml's framework.qwenvl.base_vlm",
    )
    p.add_argument(
        "--unnorm-key",
        default=None,
        help="which dataset_statistics.json entry to use when it holds several (StarVLA's unnorm_key)",
    )
    p.add_argument("--force", action="store_true", help="replace OUT if it exists")
    p.set_defaults(fn=cmd_import_starvla)
