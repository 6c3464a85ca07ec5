"""Preflight: each fault injected into a real lerobot-written dataset yields a Problem naming its key and
episodes."""

from __future__ import annotations

import pandas as pd
import pyarrow as pa

from plug_vla.data.validate import Problem, inspect, stats, validate
from plug_vla.embodiments.custom import CustomEmbodiment, CustomEmbodimentConfig

from . import faults
from .conftest import TINY, libero


def kinds(problems: list[Problem]) -> dict[tuple[str, str], tuple[int, ...]]:
    return {(p.kind, p.key): p.episodes for p in problems}


def test_clean_dataset_has_no_problems(libero_root) -> None:
    assert validate(libero_root, "t", embodiment=libero()) == []
    assert validate(libero_root) == []


def test_missing_camera_names_key_and_episodes(libero_root) -> None:
    spec = {
        "cameras": [
            {"name": "image", "key": "observation.images.image", "shape": TINY},
            {"name": "top", "key": "observation.images.top", "shape": TINY},
        ],
        "state": [{"key": "observation.state", "dim": 8}],
        "action": [{"key": "action", "dim": 7}],
    }
    probs = validate(libero_root, "t", embodiment=CustomEmbodiment(CustomEmbodimentConfig(spec=spec)))
    assert kinds(probs) == {("missing_camera", "observation.images.top"): (0, 1)}
    assert "observation.images.top" in str(probs[0]) and "episodes 0, 1" in str(probs[0])


def test_wrong_shapes(libero_root, tmp_path) -> None:
    # declared vs stored: LIBERO's default 256x256 cameras against 16x16 frames, and a 9-D state slice
    spec = {
        "cameras": [{"name": "image", "key": "observation.images.image", "shape": [3, 256, 256]}],
        "state": [{"key": "observation.state", "dim": 9}],
        "action": [{"key": "action", "dim": 7}],
    }
    got = kinds(validate(libero_root, "t", embodiment=CustomEmbodiment(CustomEmbodimentConfig(spec=spec))))
    assert got[("shape", "observation.images.image")] == (0, 1)
    assert got[("shape", "observation.state")] == (0, 1)
    # rows of one episode with a different width than info.json declares
    root = faults.copy(libero_root, tmp_path / "ds")
    faults.edit_row_vectors(root, "action", 1, lambda r, fi: r[:6], ragged=True)
    assert kinds(validate(root))[("shape", "action")] == (1,)


def test_timestamp_drift(libero_root, tmp_path) -> None:
    root = faults.copy(libero_root, tmp_path / "ds")

    def drift(t: pa.Table) -> pa.Table:
        ts = [
            x + (0.013 * fi if e == 1 else 0.0)
            for x, e, fi in zip(
                t["timestamp"].to_pylist(),
                t["episode_index"].to_pylist(),
                t["frame_index"].to_pylist(),
                strict=True,
            )
        ]
        return faults.set_column(t, "timestamp", ts)

    faults.rewrite_data(root, drift)
    probs = validate(root)
    assert kinds(probs) == {("timestamp", "timestamp"): (1,)}
    assert "0.117" in probs[0].message  # 9 frames x 13 ms


def test_nan_in_data_and_stats(libero_root, tmp_path) -> None:
    root = faults.copy(libero_root, tmp_path / "ds")
    faults.edit_row_vectors(
        root, "observation.state", 1, lambda r, fi: [float("nan")] + r[1:] if fi == 4 else r
    )
    faults.edit_json(
        root / "meta" / "stats.json",
        lambda d: d["observation.state"].__setitem__(
            "mean", [float("nan")] + d["observation.state"]["mean"][1:]
        ),
    )
    got = kinds(validate(root, "t", embodiment=libero()))
    assert got[("nan", "observation.state")] == (1,)
    assert ("stats_nan", "observation.state") in got


def test_zero_variance_stats(libero_root, tmp_path) -> None:
    root = faults.copy(libero_root, tmp_path / "ds")
    faults.edit_json(root / "meta" / "stats.json", lambda d: d["action"]["std"].__setitem__(2, 0.0))
    probs = validate(root, "t", embodiment=libero())
    assert kinds(probs) == {("zero_variance", "action"): (0, 1)}
    assert "dims [2]" in probs[0].message
    # the gripper (dim 6) is a declared exception: a constant gripper is not a problem for LIBERO
    root2 = faults.copy(libero_root, tmp_path / "ds2")
    faults.edit_json(root2 / "meta" / "stats.json", lambda d: d["action"]["std"].__setitem__(6, 0.0))
    assert validate(root2, "t", embodiment=libero()) == []
    assert kinds(validate(root2))[("zero_variance", "action")] == (0, 1)  # without an embodiment: flagged


def test_missing_tasks(libero_root, tmp_path) -> None:
    root = faults.copy(libero_root, tmp_path / "ds")
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    tasks[tasks["task_index"] != 1].to_parquet(root / "meta" / "tasks.parquet")
    got = kinds(validate(root))
    assert got[("missing_task", "task_index")] == (1,)
    assert got[("missing_task", "tasks")] == (1,)


def test_missing_video_and_old_version(libero_root, tmp_path) -> None:
    root = faults.copy(libero_root, tmp_path / "ds")
    next((root / "videos" / "observation.images.wrist_image").rglob("*.mp4")).unlink()
    assert kinds(validate(root)) == {("missing_video", "observation.images.wrist_image"): (0, 1)}
    faults.edit_json(root / "meta" / "info.json", lambda d: d.__setitem__("codebase_version", "v2.1"))
    (p,) = validate(root)
    assert p.kind == "version" and "lerobot.scripts.convert_dataset_v21_to_v30" in p.message


def test_model_space_problems_need_an_embodiment(write, tmp_path) -> None:
    from .conftest import r1pro

    emb = r1pro()
    root = faults.copy(write(emb, "r1pro"), tmp_path / "ds")
    assert validate(root, "t", embodiment=emb) == []
    # a torso that never moves: the raw std is zero, so the relative torso actions are constant too
    for key in ("observation.state.torso", "action.torso"):
        for ep in (0, 1):
            faults.edit_row_vectors(root, key, ep, lambda r, fi: [0.5] * 4)
    got = kinds(validate(root, "t", embodiment=emb))
    assert any(k == "model_stats" for k, _ in got), got


def test_inspect_and_stats_render(libero_root) -> None:
    text = inspect(libero_root, "t")
    assert "v3.0" in text and "10 fps" in text and "observation.images.wrist_image" in text and "h264" in text
    assert "2 episodes, 20 frames, 2 tasks" in text
    raw = stats(libero_root, "t")
    assert "observation.state" in raw and "q99" in raw
    model = stats(libero_root, "t", embodiment=libero())
    assert "state:observation.state:0:8" in model and "action:action:0:6" in model
