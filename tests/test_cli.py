"""The real CLI on tiny inputs: bad inputs fail fast naming the key, training through a plugin."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import run_cli


def _data(ds: Path) -> str:
    return f"++data.datasets=[{{root: '{ds}', repo_id: local/demo_pick}}]"


def _train(ds: Path, runs: Path, *extra: str, site: Path | None = None):
    return run_cli(
        "train",
        "demo/pick",
        _data(ds),
        f"++run.root='{runs}'",
        "trainer.max_steps=2",
        "trainer.enable_progress_bar=false",
        *extra,
        site=site,
    )


def _no_run_dir(runs: Path) -> None:
    assert not runs.exists() or not any(runs.rglob("*")), f"left behind: {list(runs.rglob('*'))[:5]}"


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["head=fllow"], "Did you mean 'flow'"),
        (["backbone=timmm"], "unknown backbone 'timmm'"),
        (["embodiment=demo_armm"], "Did you mean 'demo_arm'"),
    ],
)
def test_unknown_component(tiny_demo_dataset: Path, tmp_path: Path, args: list[str], needle: str) -> None:
    runs = tmp_path / "runs"
    r = _train(tiny_demo_dataset, runs, *args)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr  # one clear line, no traceback
    _no_run_dir(runs)


def test_recipe_name_typo(tmp_path: Path) -> None:
    r = run_cli("train", "demo/pik")
    assert r.returncode == 2
    assert "unknown recipe 'demo/pik'" in r.stderr and "Did you mean 'demo/pick'" in r.stderr


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("trainer.max_stpes=3", "trainer.max_stpes"),
        ("head.hiden=3", "head.hiden"),
        ("optim.lr=fast", "optim.lr"),
    ],
)
def test_recipe_key_typo(tiny_demo_dataset: Path, tmp_path: Path, override: str, needle: str) -> None:
    runs = tmp_path / "runs"
    r = _train(tiny_demo_dataset, runs, override)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr
    _no_run_dir(runs)


def test_wrong_dataset_key(tiny_demo_dataset: Path, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    r = _train(tiny_demo_dataset, runs, "embodiment.state_key=observation.stat")
    assert r.returncode == 2, r.stderr
    assert "'observation.stat'" in r.stderr and "missing" in r.stderr
    _no_run_dir(runs)


def test_missing_camera(tiny_demo_dataset: Path, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    r = _train(tiny_demo_dataset, runs, "embodiment.wrist_key=observation.images.gripper")
    assert r.returncode == 2, r.stderr
    assert "'observation.images.gripper'" in r.stderr and "camera" in r.stderr
    _no_run_dir(runs)


def test_wrong_camera_shape(tiny_demo_dataset: Path, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    r = _train(tiny_demo_dataset, runs, "embodiment.image_size=64")
    assert r.returncode == 2, r.stderr
    assert "observation.images.front" in r.stderr and "(96, 96, 3)" in r.stderr and "(64, 64, 3)" in r.stderr
    _no_run_dir(runs)


def test_missing_dataset(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    r = _train(tmp_path / "nowhere", runs)
    assert r.returncode == 2
    assert "no LeRobot dataset at" in r.stderr
    _no_run_dir(runs)


def test_train_writes_run_dir(tiny_demo_dataset: Path, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    r = _train(tiny_demo_dataset, runs)
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads(r.stdout[r.stdout.index("{") :])
    run = Path(result["run_dir"])
    assert run.parent.parent == runs
    for rel in (
        "config.yaml",
        "config.json",
        "logs/metrics.csv",
        "checkpoints/latest",
        "policy/manifest.json",
        "policy/model.safetensors",
        "policy/stats.json",
        "policy/assets/backbone",
    ):
        assert (run / rel).exists(), rel
    assert result["steps"] == 2


def test_train_with_plugin_head(tiny_demo_dataset: Path, tmp_path: Path, site_example: Path) -> None:
    runs = tmp_path / "runs"
    r = _train(tiny_demo_dataset, runs, "head=pooled_mlp", site=site_example)
    assert r.returncode == 0, r.stderr[-3000:]
    cfg = json.loads((next(runs.rglob("policy")) / "config.json").read_text())
    assert cfg["head"]["name"] == "pooled_mlp"


def test_plugin_recipe_trains(tiny_demo_dataset: Path, tmp_path: Path, site_example: Path) -> None:
    runs = tmp_path / "runs"
    r = run_cli(
        "train",
        "example/pick_pooled",
        _data(tiny_demo_dataset),
        f"++run.root='{runs}'",
        "trainer.max_steps=2",
        "trainer.enable_progress_bar=false",
        site=site_example,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert (next(runs.rglob("policy")) / "model.safetensors").exists()


def test_help_lists_commands() -> None:
    r = run_cli("--help")
    assert r.returncode == 0
    for cmd in ("list", "train", "eval", "demo", "recipes", "validate", "cp", "serve", "data"):
        assert cmd in r.stdout


def test_validate_and_cp(tmp_path: Path) -> None:
    r = run_cli("validate", "demo/pick", "head=flow")
    assert r.returncode == 0, r.stderr
    assert "valid" in r.stdout and "flow" in r.stdout
    r = run_cli("cp", "demo/pick", str(tmp_path / "mine.yaml"))
    assert r.returncode == 0, r.stderr
    r = run_cli("validate", str(tmp_path / "mine.yaml"))
    assert r.returncode == 0, r.stderr


def test_train_with_weight_ema_saves_the_average(tiny_demo_dataset: Path, tmp_path: Path) -> None:
    """``trainer.ema_decay`` adds Lightning's EMAWeightAveraging: the saved policy holds the average
    (different from the same run without it)."""
    import torch
    from safetensors.torch import load_file

    def weights(*extra: str) -> dict:
        runs = tmp_path / ("runs" + str(len(extra)))
        r = _train(tiny_demo_dataset, runs, *extra)
        assert r.returncode == 0, r.stderr[-3000:]
        return load_file(next(runs.rglob("policy/model.safetensors")))

    plain, ema = weights(), weights("++trainer.ema_decay=0.5", "++trainer.ema_start_step=1")
    assert plain.keys() == ema.keys()
    assert any(not torch.equal(plain[k], ema[k]) for k in plain)
