"""``plug-vla predict --chunking``: one recorded episode replayed through the chunk execution.

The expected executed actions are written out here from the policy's own chunks at every frame
(computed in this test through lerobot's reader and the policy's API): ACT's weights exp(-m i),
i = 0 for the oldest chunk, and plain replanning's first K actions of every K-th chunk.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from plug_vla.cli.main import main


@pytest.fixture(scope="module")
def chunks(tiny_policy_dir: Path, tiny_demo_dataset: Path) -> tuple[list[np.ndarray], np.ndarray]:
    """Every frame of episode 0: the policy's raw chunk there, and the recorded action."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from plug_vla.compose.policy import VLAPolicy

    torch.set_num_threads(1)
    policy = VLAPolicy.from_dir(tiny_policy_dir).eval()
    emb, h = policy.embodiment, policy.head.horizon
    ds = LeRobotDataset(
        "local/demo_pick",
        root=str(tiny_demo_dataset),
        episodes=[0],
        delta_timestamps={"action": [i / 10 for i in range(h)]},
        return_uint8=True,
    )
    out = []
    with torch.no_grad():
        for i in range(len(ds)):
            item = torch.utils.data.default_collate([ds[i]])
            obs, _ = emb.encode(item)
            state = {"observation.state": item["observation.state"].numpy()}
            out.append(np.asarray(emb.decode(policy.predict_chunk(obs), state), np.float64)[0])
    recorded = np.stack([np.asarray(ds.hf_dataset[i]["action"]) for i in range(len(ds))])
    return out, recorded


def predict(tiny_policy_dir: Path, dataset: Path, tmp_path: Path, *chunking: str) -> dict:
    out = tmp_path / "predict.json"
    flags = [a for kv in chunking for a in ("--chunking", kv)]
    rc = main(
        [
            "predict",
            str(tiny_policy_dir),
            str(dataset),
            "--episodes",
            "0",
            "--frames",
            "2",
            "--out",
            str(out),
            *flags,
        ]
    )
    assert rc == 0
    return json.loads(out.read_text())["replay"]


def test_predict_replays_the_episode_with_acts_ensembling(
    tiny_policy_dir: Path,
    tiny_demo_dataset: Path,
    tmp_path: Path,
    chunks: tuple[list[np.ndarray], np.ndarray],
) -> None:
    per_frame, recorded = chunks
    h, decay = per_frame[0].shape[0], 0.3
    assert np.abs(per_frame[0][1:] - per_frame[1][:-1]).max() > 1e-4  # the chunks really differ
    rep = predict(tiny_policy_dir, tiny_demo_dataset, tmp_path, "mode=ensemble", f"ensemble_decay={decay}")
    got = np.asarray(rep["executed"])
    assert rep["steps"] == len(per_frame) == len(got) and rep["chunks"] == len(per_frame)
    for t in range(len(got)):
        cover = [s for s in range(t + 1) if t - s < h]  # oldest first
        w = [math.exp(-decay * i) for i in range(len(cover))]
        want = sum(wi * per_frame[s][t - s] for wi, s in zip(w, cover, strict=True)) / sum(w)
        np.testing.assert_allclose(got[t], want, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(rep["recorded"]), recorded, atol=1e-5)
    assert rep["l1_raw"] == pytest.approx(float(np.abs(got - recorded).mean()), abs=1e-5)


def test_predict_replays_the_episode_replanning_every_k(
    tiny_policy_dir: Path,
    tiny_demo_dataset: Path,
    tmp_path: Path,
    chunks: tuple[list[np.ndarray], np.ndarray],
) -> None:
    per_frame, _ = chunks
    k = 3
    rep = predict(tiny_policy_dir, tiny_demo_dataset, tmp_path, "mode=replan", f"execute={k}")
    got = np.asarray(rep["executed"])
    want = np.stack([per_frame[k * (t // k)][t % k] for t in range(len(per_frame))])
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    assert rep["chunks"] == math.ceil(len(per_frame) / k)
