"""``plug-vla data view``: the mp4 shows the episode's own frames, in order, over its curves with a
moving cursor; the PNG summary is written. Checked against lerobot's own decoder of the dataset."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.conftest import shared_dir

from . import scenes


@pytest.fixture(scope="module")
def clean_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    with shared_dir(tmp_path_factory, "scene_v1_clean") as root:
        if not (root / "meta" / "info.json").is_file():
            scenes.write_scene(root, "clean")
    return root


def test_data_view_writes_the_episode_frames_over_its_curves(
    clean_scene: Path, tmp_path: Path, capsys
) -> None:
    import av
    from lerobot.datasets.video_utils import decode_video_frames

    from plug_vla.cli.main import main

    ep, n = 1, scenes.FRAMES
    assert main(["data", "view", str(clean_scene), "--episode", str(ep), "--out", str(tmp_path)]) == 0
    mp4, png = tmp_path / f"episode_{ep}.mp4", tmp_path / f"episode_{ep}.png"
    assert str(mp4) in capsys.readouterr().out and png.stat().st_size > 10_000
    with av.open(str(mp4)) as c:
        frames = np.stack([f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])])
    assert len(frames) == n
    # the episode's frames as lerobot decodes them from the dataset (episode 1 starts after episode 0)
    video = next((clean_scene / "videos" / scenes.CAMERA).rglob("*.mp4"))
    ts = [(n * ep + i) / scenes.FPS for i in range(n)]
    ref = (
        decode_video_frames(video, ts, 0.5 / scenes.FPS, None, return_uint8=True)
        .numpy()
        .transpose(0, 2, 3, 1)
    )
    s = scenes.SIZE
    top = frames[:, :s, :s].astype(float)
    dist = np.abs(top[:, None] - ref[None].astype(float)).mean((2, 3, 4))  # view frame i vs dataset frame j
    moving = [i for i in range(n) if np.abs(ref[i].astype(float) - ref[max(0, i - 1)]).mean() > 3]
    assert len(moving) > 10 and all(dist[i].argmin() == i or dist[i, i] < 4 for i in moving)
    # the cursor (a red band) walks right under the cameras, one step per frame
    red = (frames[:, s:, :, 0] > 180) & (frames[:, s:, :, 1] < 90) & (frames[:, s:, :, 2] < 90)
    cols = [int(np.bincount(np.nonzero(r)[1]).argmax()) for r in red]
    assert all(b > a for a, b in zip(cols, cols[1:], strict=False)), cols


def test_lerobot_dataset_viz_runs_from_the_setup(clean_scene: Path, tmp_path: Path) -> None:
    """lerobot's own viewer (rerun) on a dataset, saving the recording instead of opening a window."""
    import os
    import subprocess
    import sys

    exe = Path(sys.executable).with_name("lerobot-dataset-viz")
    args = ["--repo-id", "test/scene", "--root", str(clean_scene), "--episode-index", "0"]
    r = subprocess.run(
        [str(exe), *args, "--save", "1", "--output-dir", str(tmp_path), "--num-workers", "0"],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    assert r.returncode == 0, r.stderr[-2000:]
    (rrd,) = tmp_path.glob("*.rrd")
    assert rrd.stat().st_size > 10_000
