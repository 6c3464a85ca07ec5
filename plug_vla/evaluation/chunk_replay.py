"""``plug-vla predict --chunking ...``: one recorded episode replayed through the chunk execution.

``predict`` alone samples one chunk per frame and compares it with the recorded chunk. A robot does
not run chunks that way: it runs some actions of each, replans, ensembles or inpaints, exactly as
``ChunkExecution`` says. This replays every frame of one episode in order through the same
``ChunkExecutor`` that ``plug-vla eval`` and ``plug-vla serve --chunking`` use (observations from the
recording, so the loop is open: the policy never sees the effect of its own actions) and reports
the executed actions against the recorded ones, with the jerk of both.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from plug_vla.heads.chunking import ChunkExecution, jerk


def replay_episode(
    policy_dir: str | Path,
    root: str | Path,
    chunking: ChunkExecution,
    repo_id: str | None = None,
    episode: int = 0,
    seed: int = 0,
) -> dict[str, Any]:
    """Executed vs recorded raw actions over every frame of ``episode``, in the dataset's layout."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from plug_vla.compose.load import load_policy
    from plug_vla.core.contracts import ActionChunk
    from plug_vla.data.datamodule import FrameSource
    from plug_vla.evaluation.evaluate import PolicyActor

    root = Path(root)
    policy = load_policy(policy_dir).eval()  # a policy dir, a training checkpoint or a run dir
    emb, horizon = policy.embodiment, int(policy.head.horizon)
    actor = PolicyActor(policy, chunking)  # its raw -> model-space hand-over for RTC's old tail
    ds = LeRobotDataset(
        repo_id or f"local/{root.name}",
        root=str(root),
        episodes=[episode],
        delta_timestamps=emb.delta_timestamps(ds_fps(root), horizon),
        return_uint8=True,
    )
    src = FrameSource(ds, emb.dataset_keys(), [c.key for c in emb.cameras()], 0)
    refs = {vk.relative_to for vk in emb.action_keys() if vk.relative_to} | {k.key for k in emb.state_keys()}
    state_keys = {k.key for k in emb.state_keys()}
    invalid = 0

    def predict(frame: tuple[Any, dict[str, np.ndarray]], prefix: Any, weights: Any) -> torch.Tensor:
        nonlocal invalid
        obs, state_raw = frame
        kw: dict[str, Any] = {}
        if prefix is not None:
            states = {k: v for k, v in state_raw.items() if k in state_keys}
            kw = {"prefix_actions": actor._to_model(prefix, states), "prefix_weights": weights}
        chunk = policy.predict_chunk(obs, **kw)
        if chunk.valid is not None:
            invalid += int((~chunk.valid.bool()).sum())
        return torch.as_tensor(emb.decode(chunk, state_raw), dtype=torch.float32)

    executor = chunking.executor(predict, horizon)
    torch.manual_seed(seed)
    executed, recorded = [], []
    with torch.no_grad():
        for i in range(len(src)):
            batch = torch.utils.data.default_collate([src[i]])
            obs, target = emb.encode(batch)
            assert target is not None
            state_raw = {k: batch[k].numpy() for k in refs if k in batch}
            executed.append(executor((obs, state_raw))[0].numpy())
            recorded.append(emb.decode(ActionChunk(target.actions), state_raw)[0, 0])
    ex, rec = np.stack(executed), np.stack(recorded)
    return {
        "episode": episode,
        "chunking": chunking.describe(horizon),
        "steps": len(ex),
        "chunks": len(executor.boundaries) + 1 if len(ex) else 0,
        "invalid_chunks": invalid,
        "l1_raw": float(np.abs(ex - rec).mean()),
        "jerk": jerk(ex[None]),
        "jerk_recorded": jerk(rec[None]),
        "executed": ex.round(6).tolist(),
        "recorded": rec.round(6).tolist(),
    }


def ds_fps(root: Path) -> float:
    import json

    return float(json.loads((root / "meta" / "info.json").read_text())["fps"])
