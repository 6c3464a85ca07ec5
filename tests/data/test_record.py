"""record_dataset writes a genuine LeRobot v3.0 dataset from the MuJoCo expert that reloads offline
and feeds DemoArm's encode / decode."""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from plug_vla.core.contracts import ActionChunk
from plug_vla.data.record import EPISODES_SIDECAR, RecordReport, record_dataset, rollout_expert
from plug_vla.embodiments.demo_arm import DemoArm
from plug_vla.sims.mujoco.env import MujocoPickEnv, MujocoPickEnvConfig

REPO = "local/demo_pick"
HORIZON = 5


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, RecordReport]:
    root = tmp_path_factory.mktemp("rec") / "ds"
    report = record_dataset(MujocoPickEnv, root, REPO, episodes=3, seeds=range(40, 50), progress=False)
    return root, report


def load(root: Path, **kw):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    os.environ["HF_HUB_OFFLINE"] = "1"
    return LeRobotDataset(REPO, root=root, **kw)


def test_report(recorded: tuple[Path, RecordReport]) -> None:
    root, rep = recorded
    assert rep.episodes_written == 3 and rep.seeds_written == [40, 41, 42] and rep.seeds_failed == []
    assert rep.expert_success_rate == 1.0 and rep.seeds_used == [40, 41, 42]
    assert rep.per_task == {"pick up the red cube": [2, 2], "pick up the blue cube": [1, 1]}
    assert rep.frames > 3 * 5 and rep.dataset_bytes > 0 and rep.vcodec == "h264"  # a pick: ~10 steps
    assert "3 episodes" in rep.summary()


def test_reloads_offline_with_keys_shapes_and_tasks(recorded: tuple[Path, RecordReport]) -> None:
    root, rep = recorded
    ds = load(root)
    assert ds.meta.info.codebase_version == "v3.0"
    assert (ds.num_episodes, ds.num_frames, ds.fps) == (3, rep.frames, 10)
    assert ds.meta.robot_type == "demo_arm"
    assert sorted(ds.meta.video_keys) == ["observation.images.front", "observation.images.wrist"]
    assert (root / "meta" / "stats.json").is_file() and (root / "meta" / "tasks.parquet").is_file()
    row = ds[0]
    assert row["observation.images.front"].shape == row["observation.images.wrist"].shape == (3, 96, 96)
    assert row["observation.state"].shape == (10,) and row["action"].shape == (4,)
    assert row["task"] == "pick up the red cube"  # seed 40 -> task 0
    assert set(ds.meta.tasks.index) == {"pick up the red cube", "pick up the blue cube"}


def test_rows_match_a_fresh_rollout(recorded: tuple[Path, RecordReport]) -> None:
    """Vectors are stored exactly; video frames within a few grey levels (yuv444p h264)."""
    root, _ = recorded
    ds = load(root)
    ep = rollout_expert(MujocoPickEnv(), 40)
    for t in (0, len(ep.frames) // 2, len(ep.frames) - 1):
        row = ds[t]
        assert np.array_equal(row["observation.state"].numpy(), ep.frames[t]["observation.state"])
        assert np.array_equal(row["action"].numpy(), ep.frames[t]["action"])
        for cam in ("front", "wrist"):
            key = f"observation.images.{cam}"
            dec = row[key].permute(1, 2, 0).numpy() * 255.0
            assert np.abs(dec - ep.frames[t][key]).mean() < 3.0, (t, cam)


def test_demo_arm_encodes_a_collated_batch_and_decode_inverts(recorded: tuple[Path, RecordReport]) -> None:
    root, _ = recorded
    emb = DemoArm(DemoArm.Config())
    ds = load(root, delta_timestamps=emb.delta_timestamps(10, HORIZON))
    emb.set_stats(ds.meta.stats)
    batch = next(iter(DataLoader(ds, batch_size=8, shuffle=True, generator=torch.Generator().manual_seed(0))))
    obs, target = emb.encode(batch)
    obs.check(emb.schema)
    assert obs.images["front"].dtype == torch.uint8 and obs.images["wrist"].shape == (8, 3, 96, 96)
    assert obs.state.shape == (8, 10) and len(obs.instruction) == 8
    assert target is not None and target.actions.shape == (8, HORIZON, 4)
    assert target.actions[..., :3].abs().max() <= 1.0 + 1e-5  # min_max over the dataset
    assert set(target.actions[..., 3].unique().tolist()) <= {-1.0, 1.0}  # gripper left as is
    raw = emb.decode(ActionChunk(target.actions), {"observation.state": batch["observation.state"]})
    np.testing.assert_allclose(raw, batch["action"].numpy(), atol=1e-5)
    # a simulator observation goes through the same declaration
    env = MujocoPickEnv()
    o = emb.encode_env(env.reset(1), env.instruction)
    o.check(emb.schema)
    env.close()


def test_failures_are_counted_and_optionally_written(tmp_path: Path) -> None:
    short = functools.partial(MujocoPickEnv, MujocoPickEnvConfig(image_size=32, max_steps=4))
    with pytest.warns(UserWarning, match="wrote 0 of 2"):
        rep = record_dataset(short, tmp_path / "a", REPO, episodes=2, seeds=[1, 2, 3], progress=False)
    assert (rep.episodes_written, rep.episodes_tried, rep.seeds_failed) == (0, 3, [1, 2, 3])
    rep = record_dataset(
        short,
        tmp_path / "b",
        REPO,
        episodes=2,
        seeds=[1, 2, 3],
        tasks=[1],
        only_success=False,
        progress=False,
    )
    assert rep.seeds_written == [1, 2] and rep.frames == 8 and rep.expert_success_rate == 0.0
    assert set(rep.per_task) == {"pick up the blue cube"}
    side = json.loads((tmp_path / "b" / EPISODES_SIDECAR).read_text())  # what plug-vla replay resets from
    assert [
        (e["episode_index"], e["seed"], e["task_index"], e["success"], e["length"]) for e in side["episodes"]
    ] == [
        (0, 1, 1, False, 4),
        (1, 2, 1, False, 4),
    ]
    assert side["sim"]["name"] == "mujoco" and side["sim"]["config"]["max_steps"] == 4
    with pytest.raises(FileExistsError):
        record_dataset(short, tmp_path / "b", REPO, episodes=1, seeds=[1], progress=False)


def test_worker_processes_write_the_same_data(recorded: tuple[Path, RecordReport], tmp_path: Path) -> None:
    root, _ = recorded
    rep = record_dataset(
        MujocoPickEnv, tmp_path / "w", REPO, episodes=2, seeds=range(40, 50), workers=2, progress=False
    )
    assert rep.seeds_written == [40, 41]
    one, two = load(root), load(tmp_path / "w")
    n = two.num_frames
    for key in ("observation.state", "action"):
        a = torch.stack([one.hf_dataset[i][key] for i in range(n)])
        b = torch.stack([two.hf_dataset[i][key] for i in range(n)])
        assert torch.equal(torch.as_tensor(a), torch.as_tensor(b)), key
    # the sidecar's seeds, tasks and executed (noisy) actions do not depend on the workers either
    side = [json.loads((r / EPISODES_SIDECAR).read_text())["episodes"] for r in (root, tmp_path / "w")]
    assert side[1] == side[0][:2] and all("executed_action" in e for e in side[1])


def test_an_unpicklable_factory_falls_back_to_this_process(tmp_path: Path) -> None:
    with pytest.warns(UserWarning, match="does not pickle"):
        rep = record_dataset(
            lambda: MujocoPickEnv(MujocoPickEnvConfig(image_size=32)),
            tmp_path / "l",
            REPO,
            episodes=1,
            seeds=[3],
            workers=2,
            progress=False,
        )
    assert rep.episodes_written == 1 and str(rep) == rep.summary()
