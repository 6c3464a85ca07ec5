"""The embodiments we have simulators for: transform then inverse returns the recorded actions, on a
LeRobot dataset that lerobot's writer filled with the simulator's own expert episodes (MuJoCo demo
arm, ManiSkill Panda, LIBERO Franka). The other embodiments run the same check on synthetic values in
their schema (test_roundtrip.py)."""

from __future__ import annotations

import functools
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from plug_vla.core.contracts import ActionChunk
from plug_vla.core.registry import EMBODIMENTS
from plug_vla.data.stats import model_space_stats
from plug_vla.embodiments.base import _vec

HORIZON = 4
PX = 32


def _maniskill_skip() -> str | None:
    if importlib.util.find_spec("mani_skill") is None:
        return "mani_skill not installed (.[sims])"
    from plug_vla.sims.maniskill import rendering_available

    ok, why = rendering_available()
    return None if ok else f"SAPIEN cannot find a rendering device ({why})"


def _record(factory, root: Path, repo_id: str) -> Path:
    from plug_vla.data.record import record_dataset

    rep = record_dataset(factory, root, repo_id, episodes=1, seeds=[3], only_success=False, progress=False)
    assert rep.episodes_written == 1
    return root


def _roundtrip(emb, root: Path, frames: int = 16) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    fps = LeRobotDataset("t", root=root).fps
    ds = LeRobotDataset("t", root=root, delta_timestamps=emb.delta_timestamps(fps, HORIZON))
    emb.set_stats(model_space_stats(emb, ds, horizon=HORIZON))
    idx = np.linspace(0, len(ds) - 1, min(frames, len(ds))).round().astype(int)  # includes the padded tail
    batch = default_collate([ds[int(i)] for i in idx])
    obs, target = emb.encode(batch)
    obs.check(emb.schema)
    assert torch.isfinite(target.actions).all() and target.is_pad.any()
    state_raw = {k.key: batch[k.key] for k in emb.state_keys() if k.key in batch}
    decoded = emb.decode(ActionChunk(target.actions), state_raw)
    raw = torch.cat([_vec(batch[k.key], 3)[..., k.start : k.start + k.dim] for k in emb.action_keys()], -1)
    assert decoded.shape == tuple(raw.shape) == (len(idx), HORIZON, emb.raw_action_dim)
    np.testing.assert_allclose(decoded, raw.numpy(), atol=2e-4, rtol=1e-4)


def test_demo_arm_on_mujoco_expert_episodes(tiny_demo_dataset: Path) -> None:
    cls = EMBODIMENTS.get("demo_arm")
    _roundtrip(cls(cls.Config()), tiny_demo_dataset)


@pytest.mark.skipif(_maniskill_skip() is not None, reason=str(_maniskill_skip()))
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_maniskill_panda_on_maniskill_expert_episodes(tmp_path: Path) -> None:
    from plug_vla.sims.maniskill import ManiSkillEnv, ManiSkillEnvConfig

    cfg = ManiSkillEnvConfig(tasks=["PickCube-v1"], image_size=PX, render_size=PX, max_steps=20)
    root = _record(functools.partial(ManiSkillEnv, cfg), tmp_path / "ds", "plug_vla/ms_roundtrip")
    cls = EMBODIMENTS.get("maniskill_panda")
    _roundtrip(cls(cls.Config(image_size=PX)), root)


@pytest.mark.skipif(importlib.util.find_spec("libero") is None, reason="libero not installed (.[sims])")
def test_libero_franka_on_libero_expert_episodes(tmp_path: Path) -> None:
    from plug_vla.sims.libero import LiberoEnv, LiberoEnvConfig

    cfg = LiberoEnvConfig(suite="libero_goal", task_ids=[8], image_size=PX, max_steps=20)
    root = _record(functools.partial(LiberoEnv, cfg), tmp_path / "ds", "plug_vla/libero_roundtrip")
    cls = EMBODIMENTS.get("libero_franka")
    _roundtrip(cls(cls.Config(image_shapes={"image": [3, PX, PX], "wrist_image": [3, PX, PX]})), root)
