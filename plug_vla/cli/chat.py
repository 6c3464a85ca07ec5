"""``plug-vla chat <model> --image FILE "question"``: the backbone's own language model answers.

The Embodied-R1.5 guide's first checklist item ("does the VLM inference run with vLLM or HF?"):
a local Hugging Face VLM folder, or a policy directory / checkpoint / run directory whose backbone
is a VLM, generates text through transformers' processor, chat template and ``generate``
(``plug_vla.evaluation.chat``). Pointing answers (``"point_2d": [x, y]`` in [0, 1000]) are also
printed in pixels of the first image.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

EXAMPLES = """examples (docs/EVAL.md; tests/cli/test_chat.py runs them):
  plug-vla chat models/Embodied-R1.5 --image scene.png --max-new-tokens 32 "Point to the red bowl."
  plug-vla chat runs/libero-goal/policy --image scene.png --max-new-tokens 16 "What is on the table?"
"""


def cmd_chat(args: argparse.Namespace) -> int:
    from plug_vla.evaluation.chat import generate, load_chat_model, load_images, parse_points

    images = load_images(args.image or [])
    cm = load_chat_model(args.model, device=args.device, dtype=args.dtype)
    for note in cm.notes:
        print(f"note: {note}", file=sys.stderr)
    text, _ = generate(
        cm,
        images,
        args.question,
        max_new_tokens=args.max_new_tokens,
        temperature=None if args.greedy else args.temperature,
        seed=args.seed,
    )
    print(text)
    if images:
        w, h = images[0].size
        for i, p in enumerate(parse_points(text, w, h), 1):
            depth = f", depth {p.depth:g} m" if p.depth is not None else ""
            print(
                f"point {i}: x={p.pixel[0]:.1f} y={p.pixel[1]:.1f} px in {args.image[0]} ({w}x{h}; "
                f"point_2d [{p.norm[0]:g}, {p.norm[1]:g}] of 1000{depth})"
            )
    return 0


def add_parser(sub: Any) -> None:
    s = sub.add_parser(
        "chat",
        help="answer a question about images with a VLM backbone's own language model",
        description="Generate text with the language model of a Hugging Face VLM folder (config.json + "
        "weights + processor files of a supported backbone: Qwen3-VL, Qwen2.5-VL, SmolVLM, PaliGemma) or "
        "of a policy directory, checkpoint or run directory whose backbone is one, through the model's own "
        "processor, chat template and generate. Decoding is greedy unless --temperature is given. "
        'Embodied-R1.5 pointing answers ("point_2d": [x, y], normalized to 0..1000) are also printed in '
        "pixels of the first image.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    s.add_argument("model", help="a Hugging Face VLM folder, or a policy directory / checkpoint / run dir")
    s.add_argument("question", help="the user turn's text")
    s.add_argument(
        "--image", action="append", metavar="FILE", help="an image file (repeat for several; in order)"
    )
    s.add_argument("--max-new-tokens", type=int, default=256, help="most tokens to generate (default 256)")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--greedy", action="store_true", help="greedy decoding (the default)")
    g.add_argument("--temperature", type=float, default=None, help="sample at this temperature (> 0)")
    s.add_argument("--seed", type=int, default=0, help="torch seed for sampling (default 0)")
    s.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default: cuda if available)")
    s.add_argument(
        "--dtype",
        default="auto",
        choices=["auto", "float32", "bfloat16", "keep"],
        help="weights' dtype: auto = bfloat16 on a GPU, float32 on the CPU; keep = as stored",
    )
    s.set_defaults(fn=cmd_chat)
