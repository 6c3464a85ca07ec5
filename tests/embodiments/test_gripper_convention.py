"""LIBERO's two gripper conventions, declared by ``libero_franka`` and checked against the data.

The recording: one LIBERO-Goal episode of our scripted expert (``libero_expert_dataset``, LIBERO's
-1 open / +1 close), and the same episode re-written with lerobot's writer in the 1 open / 0 close
convention of StarVLA's IPEC-COMMUNITY data. For each: ``plug-vla data validate`` accepts the right
declaration and refuses the wrong one naming the values and the option; and the training targets of
each recording, decoded and mapped to LIBERO's command exactly as evaluation maps a policy's chunk,
are the expert's own commands and, executed in LIBERO, close the gripper where the data closes it
and finish the task as the expert did. The reference is the expert's recorded command stream (the
source recording), never the code under test.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from tests.conftest import run_cli

pytest.importorskip("libero", reason="libero not installed (.[sims])")

TINY = [3, 32, 32]  # the expert recording's camera size
REPO = "local/libero_goal_expert"


def _rows(root: Path) -> pd.DataFrame:
    files = sorted((root / "data").glob("*/*.parquet"))
    df = pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)
    return df.sort_values(["episode_index", "frame_index"]).reset_index(drop=True)


@pytest.fixture(scope="session")
def gripper_recordings(
    libero_expert_dataset: Path, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Path]:
    """convention -> dataset root: the expert recording, and the same frames in 1 open / 0 close."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = LeRobotDataset(REPO, root=libero_expert_dataset)
    root01 = tmp_path_factory.mktemp("gripper_open_1_close_0") / "d"
    feats = {k: v for k, v in src.meta.features.items() if v["dtype"] in ("video", "image", "float32")}
    feats = {k: v for k, v in feats.items() if k not in ("timestamp",)}
    out = LeRobotDataset.create(
        "local/libero_goal_expert_open1close0", fps=int(src.fps), features=feats, root=root01, use_videos=True
    )
    cams = [k for k, v in feats.items() if v["dtype"] in ("video", "image")]
    for i in range(len(src)):
        row = src[i]
        frame = {}
        for k in feats:
            v = row[k]
            if k in cams:  # decoded (C, H, W) floats -> the writer's (H, W, C) uint8
                v = (v.permute(1, 2, 0) * 255.0).round().clamp(0, 255).to(torch.uint8)
            frame[k] = v.numpy()
        g = frame["action"][6]
        frame["action"] = frame["action"].copy()
        frame["action"][6] = (1.0 - g) / 2.0  # -1 open -> 1, +1 close -> 0
        out.add_frame({**frame, "task": row["task"]})
    out.save_episode()
    out.finalize()
    return {"open_neg1_close_pos1": libero_expert_dataset, "open_1_close_0": root01}


def _embodiment(convention: str, root: Path | None = None):  # noqa: ANN202
    from plug_vla.embodiments.libero_franka import LiberoFranka, LiberoFrankaConfig

    emb = LiberoFranka(
        LiberoFrankaConfig(gripper_convention=convention, image_shapes={"image": TINY, "wrist_image": TINY})
    )
    if root is not None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from plug_vla.data.stats import model_space_stats

        emb.set_stats(model_space_stats(emb, LeRobotDataset(REPO, root=root)))
    return emb


def test_recordings_hold_both_conventions(gripper_recordings: dict[str, Path]) -> None:
    """The fixture itself: LIBERO's levels in the expert data, 1/0 in the re-write, both open and closed."""
    a = np.stack(_rows(gripper_recordings["open_neg1_close_pos1"])["action"].to_numpy())[:, 6]
    b = np.stack(_rows(gripper_recordings["open_1_close_0"])["action"].to_numpy())[:, 6]
    assert set(np.unique(a).tolist()) == {-1.0, 1.0}
    assert set(np.unique(b).tolist()) == {0.0, 1.0}
    np.testing.assert_array_equal(b == 0.0, a == 1.0)  # closed in both at the same frames


@pytest.mark.parametrize("data", ["open_neg1_close_pos1", "open_1_close_0"])
@pytest.mark.parametrize("declared", ["open_neg1_close_pos1", "open_1_close_0"])
def test_validate_checks_the_declaration(
    gripper_recordings: dict[str, Path], data: str, declared: str
) -> None:
    from plug_vla.data.validate import _check_gripper_convention, load_files

    probs = _check_gripper_convention(load_files(gripper_recordings[data]), _embodiment(declared))
    if data == declared:
        assert probs == []
        return
    assert [p.kind for p in probs] == ["gripper_convention"]
    msg = str(probs[0])
    assert f"gripper_convention={data}" in msg  # the option to set, with the right value
    seen = "{-1: " if data == "open_neg1_close_pos1" else "{0: "
    assert seen in msg and "action[6]" in msg, msg  # the values actually stored, and where


def test_data_validate_cli_stops_on_a_contradiction(gripper_recordings: dict[str, Path]) -> None:
    root = gripper_recordings["open_1_close_0"]
    shapes = "image_shapes={image: [3, 32, 32], wrist_image: [3, 32, 32]}"
    r = run_cli("data", "validate", str(root), shapes, "--embodiment", "libero_franka", "--media", "none")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "gripper_convention" in r.stdout and "gripper_convention=open_1_close_0" in r.stdout, r.stdout


def _commands(emb, root: Path) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """The recording's training targets as a policy emits them (normalized), decoded and mapped to
    LIBERO's command as evaluation maps a chunk; and the recorded states."""
    from plug_vla.core.contracts import ActionChunk

    df = _rows(root)
    state = torch.as_tensor(np.stack(df["observation.state"].to_numpy()), dtype=torch.float32)
    action = torch.as_tensor(np.stack(df["action"].to_numpy()), dtype=torch.float32)
    target = emb.normalize_actions({"action": action[:, None]}, {"observation.state": state})
    raw = emb.decode(ActionChunk(target), {"observation.state": state.numpy()})
    return emb.to_command(raw)[:, 0], state.numpy()


def test_both_conventions_close_the_gripper_in_libero(gripper_recordings: dict[str, Path]) -> None:
    from plug_vla.sims.libero import LiberoEnv, LiberoEnvConfig

    expert = np.stack(_rows(gripper_recordings["open_neg1_close_pos1"])["action"].to_numpy())
    cmds = {}
    for conv, root in gripper_recordings.items():
        cmds[conv], states = _commands(_embodiment(conv, root), root)
        np.testing.assert_array_equal(cmds[conv][:, 6], expert[:, 6])  # LIBERO's -1 / +1, frame by frame
        np.testing.assert_allclose(cmds[conv][:, :6], expert[:, :6], atol=1e-5)
    close_at = int(np.argmax(expert[:, 6] > 0))
    assert 0 < close_at < len(expert) - 5
    env = LiberoEnv(LiberoEnvConfig(suite="libero_goal", task_ids=[8], cameras=False))
    try:
        seed = next(s for s in range(5) if np.allclose(env.reset(s, 8)["observation.state"], states[0]))
        for conv, c in cmds.items():
            env.reset(seed, 8)
            width, success = [], False
            for a in c:
                obs, info = env.step(a)
                width.append(float(np.abs(obs["observation.state"][6:8]).sum()))
                success = success or info.success
            opened = width[close_at - 1]
            assert min(width[close_at : close_at + 10]) < opened - 0.01, (
                conv,
                width[close_at - 2 : close_at + 10],
            )
            assert success, f"{conv}: replaying the decoded targets did not finish the task as the expert did"
    finally:
        env.close()


def test_to_command_binarizes_as_starvlas_client() -> None:
    """Both branches and the threshold: StarVLA's ``1 - 2 * (g > 0.5)``, worked out by hand."""
    g = np.array([0.0, 0.2, 0.5, 0.51, 0.9, 1.0], dtype=np.float32)
    a = np.zeros((len(g), 7), dtype=np.float32)
    a[:, 0], a[:, 6] = 0.3, g
    out = _embodiment("open_1_close_0").to_command(a)
    np.testing.assert_array_equal(out[:, 6], [1, 1, 1, -1, -1, -1])  # 0 = close -> +1, 1 = open -> -1
    np.testing.assert_array_equal(out[:, :6], a[:, :6])
    same = _embodiment("open_neg1_close_pos1").to_command(a)
    np.testing.assert_array_equal(same, a)  # openpi's client: unchanged
