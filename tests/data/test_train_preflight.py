"""Training refuses to start on a broken dataset: each validator fault, injected into a real
lerobot-written dataset (the MuJoCo expert's), is an error naming the key and the episodes, raised
before the run directory exists."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pytest

from plug_vla.data.validate import DatasetError
from tests.conftest import run_cli

from . import faults


def _drop_camera(root: Path) -> None:
    faults.edit_json(root / "meta" / "info.json", lambda d: d["features"].pop("observation.images.wrist"))
    shutil.rmtree(root / "videos" / "observation.images.wrist")


def _ragged_state(root: Path) -> None:
    faults.edit_row_vectors(root, "observation.state", 2, lambda r, fi: r[:9], ragged=True)


def _drift(root: Path) -> None:
    def go(t: pa.Table) -> pa.Table:
        ts = [
            x + (0.02 * fi if e == 3 else 0.0)
            for x, e, fi in zip(
                t["timestamp"].to_pylist(),
                t["episode_index"].to_pylist(),
                t["frame_index"].to_pylist(),
                strict=True,
            )
        ]
        return faults.set_column(t, "timestamp", ts)

    faults.rewrite_data(root, go)


def _nan_stats(root: Path) -> None:
    """What a NaN in episode 4's state does to lerobot's stats: its episode stats and the aggregate."""
    f = next((root / "meta" / "episodes").glob("*/*.parquet"))
    eps = pd.read_parquet(f)
    col = "stats/observation.state/mean"
    eps[col] = [
        [float("nan"), *v[1:]] if e == 4 else v for e, v in zip(eps["episode_index"], eps[col], strict=True)
    ]
    eps.to_parquet(f)
    faults.edit_json(
        root / "meta" / "stats.json", lambda d: d["observation.state"]["mean"].__setitem__(0, float("nan"))
    )


def _zero_variance(root: Path) -> None:
    """A state dim that never changes (a sensor stuck at 0.25), in the rows and in lerobot's stats."""
    for ep in range(json.loads((root / "meta" / "info.json").read_text())["total_episodes"]):
        faults.edit_row_vectors(root, "observation.state", ep, lambda r, fi: [r[0], 0.25, *r[2:]])
    faults.edit_json(
        root / "meta" / "stats.json", lambda d: d["observation.state"]["std"].__setitem__(1, 0.0)
    )


def _missing_task(root: Path) -> None:
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    tasks[tasks["task_index"] != 1].to_parquet(root / "meta" / "tasks.parquet")


def _episodes_with_task(root: Path, task: int) -> list[int]:
    data = pd.concat(
        pd.read_parquet(f, columns=["episode_index", "task_index"])
        for f in (root / "data").glob("*/*.parquet")
    )
    return sorted(data.loc[data["task_index"] == task, "episode_index"].unique().tolist())


# fault, (kind, key), episodes named (None: every episode)
FAULTS = [
    (_drop_camera, ("missing_camera", "observation.images.wrist"), None),
    (_ragged_state, ("shape", "observation.state"), [2]),
    (_drift, ("timestamp", "timestamp"), [3]),
    (_nan_stats, ("stats_nan", "observation.state"), [4]),
    (_zero_variance, ("zero_variance", "observation.state"), None),
    (_missing_task, ("missing_task", "task_index"), "task1"),
]


def _cfg(root: Path, runs: Path) -> dict:
    from plug_vla.compose.recipes import compose_recipe, resolve

    return resolve(
        compose_recipe(
            "demo/pick",
            [
                f"++data.datasets=[{{root: '{root}', repo_id: local/demo_pick}}]",
                f"++run.root='{runs}'",
                "backbone.preset=tiny",
                "trainer.max_steps=2",
                "trainer.enable_progress_bar=false",
            ],
        )
    )


@pytest.mark.parametrize(("inject", "problem", "episodes"), FAULTS, ids=[f[1][0] for f in FAULTS])
def test_fault_stops_training_naming_key_and_episodes(
    inject, problem, episodes, tiny_demo_dataset: Path, tmp_path: Path
) -> None:
    from plug_vla.training.train import train

    root = faults.copy(tiny_demo_dataset, tmp_path / "ds")
    inject(root)
    if episodes is None:
        episodes = list(range(json.loads((root / "meta" / "info.json").read_text())["total_episodes"]))
    elif episodes == "task1":
        episodes = _episodes_with_task(root, 1)
        assert episodes, "the fixture should hold episodes of both tasks"
    runs = tmp_path / "runs"
    with pytest.raises(DatasetError) as err:
        train(_cfg(root, runs))
    found = {(p.kind, p.key): p for probs in err.value.problems.values() for p in probs}
    assert problem in found, found
    assert list(found[problem].episodes) == episodes
    kind, key = problem
    line = next(ln for ln in str(err.value).splitlines() if f"[{kind}] {key!r}" in ln)
    assert f"episodes {', '.join(map(str, episodes))}" in line
    assert "training did not start" in str(err.value)
    assert not runs.exists()  # no run directory, no checkpoint, no log


def test_cli_train_and_data_validate_report_the_same_problem(tiny_demo_dataset: Path, tmp_path: Path) -> None:
    root = faults.copy(tiny_demo_dataset, tmp_path / "ds")
    _drift(root)
    runs = tmp_path / "runs"
    r = run_cli(
        "train",
        "demo/pick",
        f"++data.datasets=[{{root: '{root}', repo_id: local/demo_pick}}]",
        f"++run.root='{runs}'",
        "backbone.preset=tiny",
        "trainer.max_steps=2",
    )
    assert r.returncode == 2, r.stderr[-3000:]
    assert (
        "[timestamp] 'timestamp'" in r.stderr and "(episodes 3)" in r.stderr and "Traceback" not in r.stderr
    )
    assert not runs.exists()
    v = run_cli("data", "validate", str(root), "--embodiment", "demo_arm")
    assert v.returncode == 1
    assert "[timestamp] 'timestamp'" in v.stdout and "(episodes 3)" in v.stdout
    ok = run_cli("data", "validate", str(tiny_demo_dataset), "--embodiment", "demo_arm")
    assert ok.returncode == 0 and "no problems" in ok.stdout
