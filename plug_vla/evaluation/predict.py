"""``plug-vla predict``: offline inference of a policy directory on frames of a LeRobot dataset.

The real-robot recipes have no simulator, and the second source document's roadmap asks for
exactly this step before any robot moves: "run offline inference on validation episodes and
compare predicted actions with ground truth". Frames are read with lerobot's own reader, encoded
as in training (dataset orientation, no simulator flip), the policy samples one chunk per frame,
and both chunks are decoded to raw actions in the dataset's layout. The error is reported, never
judged: a 2-step policy is plumbing, not quality.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np


def predict_frames(
    policy_dir: str | Path,
    root: str | Path,
    repo_id: str | None = None,
    frames: int = 4,
    episodes: list[int] | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Sample one chunk at each of ``frames`` evenly spaced frames; returns chunks and errors."""
    import torch
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from plug_vla.compose.policy import VLAPolicy
    from plug_vla.core.contracts import ActionChunk
    from plug_vla.data.datamodule import FrameSource

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"predict: no LeRobot dataset at {root} (meta/info.json missing)")
    policy = VLAPolicy.from_dir(policy_dir)
    emb, horizon = policy.embodiment, int(policy.head.horizon)
    repo_id = repo_id or f"local/{root.name}"
    meta = LeRobotDatasetMetadata(repo_id, root=str(root))
    missing = [k for k in emb.dataset_keys() if k not in meta.features]
    if missing:
        from plug_vla.core.contracts import ContractError

        raise ContractError(
            f"predict: dataset {root} lacks keys {missing} of the policy's embodiment {emb.name}"
        )
    ds = LeRobotDataset(
        repo_id,
        root=str(root),
        episodes=episodes,
        delta_timestamps=emb.delta_timestamps(meta.fps, horizon),
        return_uint8=True,
    )
    src = FrameSource(ds, emb.dataset_keys(), [c.key for c in emb.cameras()], 0)
    idx = np.unique(np.linspace(0, len(src) - 1, max(1, frames)).round().astype(int)).tolist()
    batch = torch.utils.data.default_collate([src[i] for i in idx])
    torch.manual_seed(seed)
    obs, target = emb.encode(batch)
    assert target is not None
    chunk = policy.predict_chunk(obs)
    refs = {vk.relative_to for vk in emb.action_keys() if vk.relative_to} | {k.key for k in emb.state_keys()}
    state_raw = {k: batch[k].numpy() for k in refs if k in batch}
    pred = emb.decode(chunk, state_raw)
    truth = emb.decode(ActionChunk(target.actions), state_raw)
    real = ~target.is_pad.numpy()  # steps inside the episode
    err = np.abs(pred - truth)[real]
    norm_err = _normalized_l1(chunk, target, real)
    other = _other_instruction_error(policy, obs, target, real, list(meta.tasks.index), seed)
    return {
        "policy_dir": str(policy_dir),
        "dataset": str(root),
        "frames": idx,
        "horizon": horizon,
        "action_shape": list(pred.shape),
        "finite": bool(np.isfinite(pred).all()),
        "l1_raw": float(err.mean()),
        "l1_normalized": norm_err,
        **other,
        "first_chunk": pred[0].round(5).tolist(),
    }


def _other_instruction_error(
    policy: Any, obs: Any, target: Any, real: np.ndarray, tasks: list[str], seed: int
) -> dict[str, float]:
    """The same frames told another of the dataset's instructions: does the policy read the text?

    A policy that ignores the instruction gives the same error both ways (ratio ~1); one that reads
    it misses by far more when told another task whose actions differ (the demo: 4x). Empty when
    the dataset has one instruction.
    """
    import dataclasses

    import torch

    if len(tasks) < 2:
        return {}
    swapped = [tasks[(tasks.index(t) + 1) % len(tasks)] if t in tasks else tasks[0] for t in obs.instruction]
    torch.manual_seed(seed)
    chunk = policy.predict_chunk(dataclasses.replace(obs, instruction=tuple(swapped)))
    return {"l1_normalized_other_instruction": _normalized_l1(chunk, target, real)}


def _normalized_l1(chunk: Any, target: Any, real: np.ndarray) -> float:
    """Mean |predicted - recorded| in the policy's normalized action space, steps inside the episode."""
    import torch

    return float((chunk.actions.float().cpu() - target.actions.float()).abs()[torch.as_tensor(real)].mean())


def cmd_predict(args: argparse.Namespace) -> int:
    episodes = [int(e) for e in args.episodes.split(",")] if args.episodes else None
    out = predict_frames(args.policy_dir, args.dataset, args.repo_id, args.frames, episodes, args.seed)
    from plug_vla.heads.chunking import ChunkExecution

    chunking = ChunkExecution.from_cli(args.chunking)
    if chunking is not None:  # one episode replayed through replan / ensembling / RTC
        from plug_vla.evaluation.chunk_replay import replay_episode

        out["replay"] = replay_episode(
            args.policy_dir, args.dataset, chunking, args.repo_id, episodes[0] if episodes else 0, args.seed
        )
    text = json.dumps(out, indent=1)
    if args.out:
        Path(args.out).write_text(text)
    summary = {k: v for k, v in out.items() if k != "first_chunk"}
    if "replay" in summary:
        summary["replay"] = {k: v for k, v in summary["replay"].items() if k not in ("executed", "recorded")}
    print(json.dumps(summary, indent=1))
    return 0


def add_parser(sub: Any) -> None:
    s = sub.add_parser(
        "predict", help="offline inference on dataset frames: predicted vs recorded action chunks"
    )
    s.add_argument("policy_dir")
    s.add_argument("dataset", help="a LeRobot dataset folder in the policy's embodiment schema")
    s.add_argument("--repo-id", default=None)
    s.add_argument(
        "--frames", type=int, default=4, help="frames, evenly spaced over the dataset (one chunk each)"
    )
    s.add_argument("--episodes", default=None, help="comma-separated episode indices (default: all)")
    s.add_argument("--seed", type=int, default=0, help="torch seed for sampling heads (flow, GR00T)")
    s.add_argument("--out", default=None, help="write the full result (chunks included) as JSON here")
    from plug_vla.heads.chunking import CLI_HELP

    s.add_argument(
        "--chunking",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=CLI_HELP
        + ". With it, predict also replays every frame of the first --episodes episode (default "
        "0) in order through that chunk execution and reports `replay`: executed vs recorded actions, their "
        "L1 and jerk (plug_vla/evaluation/chunk_replay.py)",
    )
    s.set_defaults(fn=cmd_predict)
