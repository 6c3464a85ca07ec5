"""Training-step cost of TimmBackbone + OFTHead on this machine's CPU (two 96x96 cameras).

    python bench/timm_oft_step.py --threads 2 --batch 64 demo resnet10t@96:3 test_convnext@96:2

Each candidate is a TimmBackbone preset name or ``model@image_size:feature_stage`` (``+shiftN`` adds
random-shift augmentation, ``+nofilm`` turns FiLM off); the OFT head
uses its "demo" preset. Reports parameters, token count, the vision tower's own forward+backward on
the stacked camera batch (B x cameras images) and the whole training step (tokenize, FiLM, both
cameras, OFT head, L1 loss, backward, AdamW), and eval-mode inference; best of ``--reps``
interleaved repetitions (the best is the least disturbed by other processes on a shared machine).

On a machine shared with other jobs, wall time is inflated by them; ``--clock cpu`` with
``--threads 1`` measures this process's own CPU time instead, which they barely disturb.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch

from plug_vla.backbones.timm import PRESETS as BB_PRESETS
from plug_vla.backbones.timm import TimmBackbone, TimmBackboneConfig
from plug_vla.core.contracts import ActionTarget, CameraSpec, Observation, Schema
from plug_vla.heads.base import HeadSpec
from plug_vla.heads.oft import OFTHead, OFTHeadConfig

CAMS = ("front", "wrist")


def backbone_config(spec: str) -> TimmBackboneConfig:
    base, *flags = spec.split("+")
    extra: dict[str, object] = {}
    for flag in flags:
        if flag.startswith("shift"):
            extra["random_shift"] = int(flag[5:])
        elif flag == "nofilm":
            extra["film"] = False
        else:
            raise SystemExit(f"unknown flag {flag!r} in {spec!r}")
    if base in BB_PRESETS:
        return TimmBackboneConfig(preset=base, **extra)  # type: ignore[arg-type]
    model, _, rest = base.partition("@")
    size, _, stage = rest.partition(":")
    return TimmBackboneConfig(
        preset="demo",
        model=model,
        image_size=int(size or 96),
        feature_stage=int(stage) if stage else None,
        **extra,  # type: ignore[arg-type]
    )


def make_obs(b: int) -> Observation:
    return Observation(
        images={c: torch.randint(0, 256, (b, 3, 96, 96), dtype=torch.uint8) for c in CAMS},
        image_masks={c: torch.ones(b, dtype=torch.bool) for c in CAMS},
        state=torch.randn(b, 10),
        instruction=tuple(("pick up the red cube", "pick up the blue cube")[i % 2] for i in range(b)),
    )


def measure(spec: str, obs: Observation, args: argparse.Namespace) -> str:
    schema = Schema(tuple(CameraSpec(c, f"observation.images.{c}", (3, 96, 96)) for c in CAMS), 10, 4)
    b = obs.batch_size
    bb = TimmBackbone(backbone_config(spec), schema)
    bb.fit_text(obs.instruction)
    head = OFTHead(OFTHeadConfig(preset=args.head, queries=args.queries), HeadSpec(bb.feature_dim, 4, 10))
    target = ActionTarget(torch.randn(b, head.horizon, 4), torch.zeros(b, head.horizon, dtype=torch.bool))
    opt = torch.optim.AdamW([*bb.parameters(), *head.parameters()], lr=1e-4)
    x = torch.randn(b * len(CAMS), 3, bb.config.image_size, bb.config.image_size)
    clock = time.process_time if args.clock == "cpu" else time.perf_counter

    def vision_only() -> None:
        bb.vision(x)[-1].mean().backward()

    def train_step() -> None:
        loss = head.loss(bb.encode(obs), obs, target).loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def infer() -> None:
        with torch.no_grad():
            head.sample(bb.encode(obs), obs)

    times: dict[str, list[float]] = {"vision": [], "step": [], "infer": []}
    fns: dict[str, Callable[[], None]] = {"vision": vision_only, "step": train_step, "infer": infer}
    for rep in range(args.reps + 1):  # the first repetition warms up and is dropped
        for name, fn in fns.items():
            bb.train(name != "infer")
            head.train(name != "infer")
            t0 = clock()
            fn()
            if rep:
                times[name].append(clock() - t0)
    n_vis = sum(p.numel() for p in bb.vision.parameters())
    n_bb = sum(p.numel() for p in bb.parameters())
    n_head = sum(p.numel() for p in head.parameters())
    best = {k: min(v) * 1e3 for k, v in times.items()}
    med = sorted(times["step"])[len(times["step"]) // 2] * 1e3
    return (
        f"{spec:32s} vision={n_vis / 1e6:5.2f}M backbone={n_bb / 1e6:5.2f}M head={n_head / 1e6:5.2f}M "
        f"tokens={bb.num_tokens:4d} vision_fwd_bwd={best['vision']:6.0f}ms train_step={best['step']:6.0f}ms "
        f"(median {med:6.0f}) infer={best['infer']:5.0f}ms"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("candidates", nargs="+")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--head", default="demo")
    ap.add_argument("--queries", default="step_dim")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"threads={args.threads} batch={args.batch} clock={args.clock} head={args.head}/{args.queries}")
    obs = make_obs(args.batch)
    for spec in args.candidates:
        print(measure(spec, obs, args), flush=True)


if __name__ == "__main__":
    main()
