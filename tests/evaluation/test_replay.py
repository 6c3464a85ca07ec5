"""plug-vla replay: a recorded expert episode played back in MuJoCo reproduces its states and its
success; a wrong seed or actions shifted by one step show up as divergence; missing seed info and an
episode out of range are clear errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.conftest import run_cli


def _frames(root: Path, episode: int) -> pd.DataFrame:
    """The episode's rows as lerobot wrote them (read here with pandas, not with the code under test)."""
    df = pd.concat([pd.read_parquet(f) for f in sorted((root / "data").glob("*/*.parquet"))])
    return df[df["episode_index"] == episode].sort_values("frame_index")


def test_sidecar_names_each_episodes_seed_and_task(tiny_demo_dataset: Path) -> None:
    from plug_vla.data.record import EPISODES_SIDECAR

    doc = json.loads((tiny_demo_dataset / EPISODES_SIDECAR).read_text())
    info = json.loads((tiny_demo_dataset / "meta" / "info.json").read_text())
    eps = doc["episodes"]
    assert doc["sim"]["name"] == "mujoco" and [e["episode_index"] for e in eps] == list(
        range(info["total_episodes"])
    )
    tasks = pd.read_parquet(tiny_demo_dataset / "meta" / "tasks.parquet")
    by_index = {int(i): str(t) for t, i in zip(tasks.index, tasks["task_index"], strict=True)}
    for e in eps:
        rows = _frames(tiny_demo_dataset, e["episode_index"])
        assert len(rows) == e["length"]
        assert by_index[int(rows["task_index"].iloc[0])] == e["instruction"]
        assert e["task_index"] == e["seed"] % 2  # the demo sim's seed_mod rule, as conftest records it
        assert e["success"] is True and len(e["executed_action"]) == e["length"]  # DART noise on


def test_expert_episode_reproduces_and_mutations_diverge(tiny_demo_dataset: Path) -> None:
    from plug_vla.evaluation.replay import replay_episode

    rep = replay_episode(tiny_demo_dataset, 2)
    recorded = np.stack(_frames(tiny_demo_dataset, 2)["observation.state"].to_numpy())
    assert rep.steps == len(recorded) and len(rep.divergence) == len(recorded)
    assert rep.recorded_success and rep.replay_success and rep.success_step == rep.steps
    assert rep.max_divergence < 1e-5 and rep.reproduced, rep.summary()

    wrong_seed = replay_episode(tiny_demo_dataset, 2, seed=rep.seed + 1)
    assert wrong_seed.first_divergent_step == 0 and not wrong_seed.reproduced

    executed = np.asarray(
        json.loads((tiny_demo_dataset / "meta" / "plug_vla_episodes.json").read_text())["episodes"][2][
            "executed_action"
        ],
        dtype=np.float32,
    )
    shifted = np.concatenate([executed[:1], executed[:-1]])  # every action one step late
    late = replay_episode(tiny_demo_dataset, 2, actions=shifted)
    assert late.first_divergent_step is not None and late.first_divergent_step >= 1
    assert late.max_divergence > 1e-3 and not late.reproduced

    # the action column (what a policy learns) lacks the recorder's DART noise: the states drift
    labels = replay_episode(tiny_demo_dataset, 2, actions="dataset")
    assert labels.actions == "dataset" and labels.max_divergence > 1e-3


def test_missing_seed_info_and_episode_out_of_range(
    tiny_demo_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from plug_vla.cli.main import main
    from plug_vla.data.record import EPISODES_SIDECAR

    n = json.loads((tiny_demo_dataset / "meta" / "info.json").read_text())["total_episodes"]
    assert main(["replay", str(tiny_demo_dataset), "--episode", str(n)]) == 2
    err = capsys.readouterr().err
    assert f"--episode {n} out of range" in err and f"episodes 0..{n - 1}" in err

    bare = tmp_path / "bare"
    shutil.copytree(tiny_demo_dataset, bare, ignore=shutil.ignore_patterns("plug_vla_episodes.json"))
    assert main(["replay", str(bare), "--episode", "0"]) == 2
    err = capsys.readouterr().err
    assert EPISODES_SIDECAR in err and "seed and task" in err and "re-record" in err

    assert main(["replay", str(tiny_demo_dataset), "sim=libero", "--episode", "0"]) == 2
    assert "recorded in sim 'mujoco'" in capsys.readouterr().err


def test_cli_replay_prints_the_verdict_and_writes_video_and_json(
    tiny_demo_dataset: Path, tmp_path: Path
) -> None:
    """The command docs/data.md shows, run as a user types it."""
    import av

    video, report = tmp_path / "replay.mp4", tmp_path / "replay.json"
    r = run_cli(
        "replay",
        str(tiny_demo_dataset),
        "sim=mujoco",
        "--episode",
        "1",
        "--video",
        str(video),
        "--json",
        str(report),
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "recorded outcome: success; replay: success" in r.stdout and "REPRODUCED" in r.stdout
    rep = json.loads(report.read_text())
    assert rep["reproduced"] and rep["episode"] == 1 and rep["max_divergence"] < 1e-5
    with av.open(str(video)) as c:
        n = sum(1 for _ in c.decode(video=0))
    assert n == rep["steps"] + 1  # the reset frame and one per replayed action
