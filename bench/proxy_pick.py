"""Synthetic stand-in for the demo pick task, to compare backbone/head settings by what they learn.

The front camera shows a red and a blue square on a textured table plus a dark gripper blob; the
wrist camera is a 2x crop around the gripper. The instruction names one cube and the target chunk
moves the end effector from its state towards that cube, so only a model that finds the *named*
cube in the image can fit it. Training uses a finite pool of episodes (a fixed scene and
instruction each, 40 frames along the approach), like a recorded demo dataset; validation uses
fresh scenes. Reported: train L1 (running mean), val L1, and how often the predicted final xy is
closer to the instructed cube than to the other one ("acc", chance 0.5).

    python bench/proxy_pick.py --steps 1000 --episodes 60 \\
        '{"name": "demo"}' '{"name": "no film", "film": false}' '{"name": "shift", "random_shift": 4}'

Each JSON argument holds TimmBackbone config keys over the demo preset, plus optional ``head``
(OFTHead keys), ``lr``, ``episodes`` and ``seed``. Runs on CUDA when available.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from plug_vla.backbones.timm import TimmBackbone, TimmBackboneConfig
from plug_vla.core.contracts import ActionTarget, CameraSpec, Observation, Schema
from plug_vla.heads.base import HeadSpec
from plug_vla.heads.oft import OFTHead, OFTHeadConfig

TASKS = ("pick up the red cube", "pick up the blue cube")
COLORS = torch.tensor([[0.85, 0.15, 0.15], [0.15, 0.25, 0.85]])
SIZE = 96
HORIZON = 8
SCHEMA = Schema(
    (CameraSpec("front", "front", (3, SIZE, SIZE)), CameraSpec("wrist", "wrist", (3, SIZE, SIZE))), 10, 4
)


def render(cubes: Tensor, which: Tensor, eef: Tensor, g: torch.Generator) -> dict[str, Tensor]:
    """cubes (N, 2, 2) and eef (N, 2) in [0, 1] image coordinates -> cameras, state, target chunk."""
    n = cubes.shape[0]
    bg = 0.55 + 0.08 * torch.rand(n, 1, SIZE // 8, SIZE // 8, generator=g)
    img = F.interpolate(bg, size=(SIZE, SIZE), mode="bilinear").repeat(1, 3, 1, 1)
    yy, xx = torch.meshgrid(torch.arange(SIZE), torch.arange(SIZE), indexing="ij")
    for k in range(2):
        cx, cy = (cubes[:, k, 0] * SIZE)[:, None, None], (cubes[:, k, 1] * SIZE)[:, None, None]
        inside = ((xx - cx).abs() < 4.5) & ((yy - cy).abs() < 4.5)
        img = torch.where(inside[:, None], COLORS[k][None, :, None, None], img)
    gx, gy = (eef[:, 0] * SIZE)[:, None, None], (eef[:, 1] * SIZE)[:, None, None]
    gripper = ((xx - gx) ** 2 + (yy - gy) ** 2) < 16
    img = torch.where(gripper[:, None], torch.full((1, 3, 1, 1), 0.1), img)
    img = (img + 0.03 * torch.randn(img.shape, generator=g)).clamp(0, 1)
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0] = theta[:, 1, 1] = 0.5
    theta[:, :, 2] = eef * 2 - 1
    grid = F.affine_grid(theta, [n, 3, SIZE, SIZE], align_corners=False)
    wrist = F.grid_sample(img, grid, align_corners=False, padding_mode="border")
    goal = cubes[torch.arange(n), which]
    t = torch.arange(1, HORIZON + 1).float().view(1, HORIZON, 1) / HORIZON
    xy = eef[:, None] + (goal - eef)[:, None] * t
    actions = torch.cat([(xy - 0.5) * 4, 1 - 2 * t.expand(n, HORIZON, 1), torch.ones(n, HORIZON, 1)], -1)
    return {
        "front": (img * 255).to(torch.uint8),
        "wrist": (wrist * 255).to(torch.uint8),
        "state": torch.cat([(eef - 0.5) * 4, 0.1 * torch.randn(n, 8, generator=g)], 1),
        "actions": actions,
        "goal": goal,
        "other": cubes[torch.arange(n), 1 - which],
        "which": which,
    }


def episodes(n: int, frames: int, seed: int) -> dict[str, Tensor]:
    g = torch.Generator().manual_seed(seed)
    cubes = torch.rand(n, 2, 2, generator=g) * 0.7 + 0.15
    close = (cubes[:, 0] - cubes[:, 1]).norm(dim=-1) < 0.25
    cubes[close, 1] = 1.0 - cubes[close, 0]
    which = torch.randint(0, 2, (n,), generator=g)
    home = torch.rand(n, 2, generator=g) * 0.7 + 0.15
    u = torch.rand(n, frames, 1, generator=g)
    path = (cubes[torch.arange(n), which] - home)[:, None] * u
    eef = home[:, None] + path + 0.02 * torch.randn(n, frames, 2, generator=g)

    def per_frame(x: Tensor) -> Tensor:
        return x[:, None].expand(n, frames, *x.shape[1:]).reshape(n * frames, *x.shape[1:])

    return render(per_frame(cubes), per_frame(which), eef.reshape(n * frames, 2), g)


def batch(data: dict[str, Tensor], idx: Tensor, device: torch.device) -> tuple[Observation, ActionTarget]:
    b = len(idx)
    ones = torch.ones(b, dtype=torch.bool, device=device)
    obs = Observation(
        images={c: data[c][idx].to(device) for c in ("front", "wrist")},
        image_masks={"front": ones, "wrist": ones},
        state=data["state"][idx].to(device),
        instruction=tuple(TASKS[i] for i in data["which"][idx].tolist()),
    )
    return obs, ActionTarget(
        data["actions"][idx].to(device), torch.zeros(b, HORIZON, dtype=torch.bool, device=device)
    )


@torch.no_grad()
def evaluate(
    bb: TimmBackbone, head: OFTHead, val: dict[str, Tensor], device: torch.device
) -> tuple[float, float]:
    bb.eval()
    head.eval()
    n = len(val["which"])
    l1 = right = 0.0
    for i in range(0, n, 128):
        idx = torch.arange(i, min(n, i + 128))
        obs, target = batch(val, idx, device)
        pred = head.sample(bb.encode(obs), obs).actions.cpu()
        l1 += float((pred - target.actions.cpu()).abs().mean()) * len(idx)
        final = pred[:, -1, :2] / 4 + 0.5
        closer = (final - val["goal"][idx]).norm(dim=-1) < (final - val["other"][idx]).norm(dim=-1)
        right += float(closer.sum())
    bb.train()
    head.train()
    return l1 / n, right / n


def run(spec: dict[str, Any], args: argparse.Namespace, val: dict[str, Tensor], device: torch.device) -> str:
    spec = dict(spec)
    name = spec.pop("name", json.dumps(spec))
    head_cfg = spec.pop("head", {})
    lr = float(spec.pop("lr", 1e-3))
    pool = episodes(int(spec.pop("episodes", args.episodes)), 40, seed=0)
    torch.manual_seed(int(spec.pop("seed", 0)))
    bb = TimmBackbone(TimmBackboneConfig(preset="demo", **spec), SCHEMA)
    bb.fit_text(TASKS)
    head = OFTHead(OFTHeadConfig(preset="demo", **head_cfg), HeadSpec(bb.feature_dim, 4, 10))
    bb.to(device)
    head.to(device)
    opt = torch.optim.AdamW([*bb.parameters(), *head.parameters()], lr=lr, weight_decay=1e-4)
    steps = args.steps

    def schedule(s: int) -> float:  # the demo recipe's: 50 warm-up steps, then cosine
        return min(1.0, (s + 1) / 50) * 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, schedule)
    g = torch.Generator().manual_seed(1)
    t0, running, log = time.perf_counter(), 0.0, []
    for s in range(1, steps + 1):
        obs, target = batch(pool, torch.randint(0, len(pool["which"]), (args.batch,), generator=g), device)
        loss = head.loss(bb.encode(obs), obs, target).loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        running = float(loss.detach()) if s == 1 else 0.98 * running + 0.02 * float(loss.detach())
        if s % max(1, steps // 4) == 0:
            l1, acc = evaluate(bb, head, val, device)
            log.append(f"{s}: tr {running:.3f} val {l1:.3f} acc {acc:.2f}")
    return f"{name:32s} | " + " | ".join(log) + f" | {time.perf_counter() - t0:.0f}s"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("configs", nargs="+", help="JSON objects, one per run")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    val = episodes(512, 1, seed=999)
    for spec in args.configs:
        print(run(json.loads(spec), args, val, device), flush=True)


if __name__ == "__main__":
    main()
