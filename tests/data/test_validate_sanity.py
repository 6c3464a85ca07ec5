"""The data sanity pass: each defect, recorded alone through lerobot's writer (``scenes.py``), is one
named finding with its episodes and measured value; the clean recording of the same scene, and the
shared synthetic LIBERO dataset, report none of them."""

from __future__ import annotations

import argparse
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from plug_vla.data.sanity import estimate_lag, fit_action, instruction_issue
from plug_vla.data.validate import Problem, validate
from tests.conftest import run_cli, shared_dir

from . import scenes

CAM = scenes.CAMERA


@pytest.fixture(scope="session")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], Path]:
    """defect -> its scene dataset, written once per session (or reused from PLUG_VLA_TEST_CACHE)."""
    cache: dict[str, Path] = {}

    def get(defect: str) -> Path:
        if defect not in cache:
            with shared_dir(tmp_path_factory, f"scene_v1_{defect}") as root:
                if not (root / "meta" / "info.json").is_file():
                    if root.exists():
                        shutil.rmtree(root)
                    scenes.write_scene(root, defect)
            cache[defect] = root
        return cache[defect]

    return get


def cli_validate(*argv: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """``plug-vla data validate ARGV`` in this process (the same parser and command function)."""
    from plug_vla.cli.data import add_parser

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    args = parser.parse_args(["data", "validate", *argv])
    capsys.readouterr()
    rc = args.fn(args)
    return rc, capsys.readouterr().out


def found(probs: list[Problem]) -> set[tuple[str, str, tuple[int, ...], str]]:
    return {(p.kind, p.key, p.episodes, p.severity) for p in probs}


def test_clean_scene_and_synthetic_report_nothing(scene, libero_root) -> None:
    assert validate(scene("clean"), "t") == []
    assert validate(libero_root, "t") == []


def test_frozen_camera(scene) -> None:
    (p,) = validate(scene("frozen"), "t")
    assert (p.kind, p.key, p.episodes, p.severity) == ("frozen_camera", CAM, (1,), "warning")
    a, b = scenes.FROZEN  # frames a..b-1 are one picture: b-a-1 unchanged steps, all while moving
    assert p.value == pytest.approx((b - a - 1) / scenes.FPS)


def test_gripper_stuck_in_one_episode(scene) -> None:
    (p,) = validate(scene("stuck"), "t")
    assert (p.kind, p.key, p.episodes, p.severity) == ("gripper_stuck", "observation.state", (1,), "warning")
    assert p.value == pytest.approx(0.0) and "action[6]" in p.message and "observation.state[6]" in p.message


def test_camera_lag(scene) -> None:
    (p,) = validate(scene("lag"), "t")
    assert (p.kind, p.key, p.severity) == ("camera_lag", CAM, "warning")
    assert p.episodes == (0, 1, 2)
    assert p.value == pytest.approx(scenes.LAG / scenes.FPS)


def test_degrees_beside_radians(scene) -> None:
    (p,) = validate(scene("degrees"), "t")
    assert (p.kind, p.key, p.episodes, p.severity) == ("action_units", "action", (0, 1, 2), "warning")
    assert p.value == pytest.approx(np.pi / 180, rel=1e-3)
    assert "dims [3, 4, 5]" in p.message and "degrees" in p.message


def test_absolute_beside_relative(scene) -> None:
    (p,) = validate(scene("mixed"), "t")
    assert (p.kind, p.key, p.episodes, p.severity) == ("action_frame", "action", (0, 1, 2), "warning")
    assert "dims [0, 1, 2] absolute" in p.message and "dims [3, 4, 5] relative" in p.message


def test_instructions_that_cannot_describe_a_task(scene) -> None:
    probs = validate(scene("instructions"), "t")
    assert found(probs) == {
        ("instruction", "tasks", (0,), "warning"),
        ("instruction", "tasks", (1,), "warning"),
        ("instruction", "tasks", (2,), "warning"),
    }
    text = "\n".join(map(str, probs))
    assert "no words" in text and "one word" in text and "repeated 3 times" in text
    for ok in scenes.TASKS + ["Pick up the alphabet soup and place it in the basket"]:
        assert instruction_issue(ok) is None, ok
    assert instruction_issue("{task}") and instruction_issue("default task") and instruction_issue("go go go")


def test_truncated_video_is_an_error_in_validate_and_the_cli(scene) -> None:
    root = scene("truncated")
    (p,) = validate(root, "t")
    assert (p.kind, p.key, p.severity) == ("video_decode", CAM, "error")
    assert p.episodes and 0 not in p.episodes  # the first episode is whole, the cut falls later
    assert "decoded" in p.message and "file-000.mp4" in p.message
    (q,) = validate(root, "t", media="probe")  # training's quick check, through lerobot's decoder
    assert (q.kind, q.key, q.severity) == ("video_decode", CAM, "error") and q.episodes[-1] == 2
    r = run_cli("data", "validate", str(root))
    assert r.returncode == 1 and "[video_decode]" in r.stdout and "Traceback" not in r.stderr, r.stderr


def test_cli_warnings_do_not_fail_unless_strict(scene, capsys) -> None:
    root = str(scene("stuck"))
    rc, out = cli_validate(root, capsys=capsys)
    assert rc == 0 and "[gripper_stuck warning]" in out and "1 warning(s)" in out
    assert cli_validate(root, "--strict", capsys=capsys)[0] == 1
    assert cli_validate(str(scene("clean")), "--strict", capsys=capsys) == (
        0,
        f"{scene('clean')}: no problems\n",
    )


def test_fit_and_lag_against_direct_numbers() -> None:
    """The two estimators on series whose answer is known by construction."""
    rng = np.random.default_rng(3)
    s = np.cumsum(rng.normal(size=60))
    assert fit_action(s[1:].copy(), s[:-1], 0.8).mode == "absolute"  # a_t = s_t+1
    rel = fit_action(np.diff(s) * 2.0, s[:-1], 0.8)
    assert rel.mode == "relative" and rel.slope == pytest.approx(0.5)  # a_t = 2 (s_t+1 - s_t)
    c = np.abs(rng.normal(size=80))
    for lag in (0, 2, 5):
        m = np.r_[np.zeros(lag), c[: len(c) - lag]]  # image motion = command motion, ``lag`` late
        got, r = estimate_lag([(m, c)], 8)
        assert got == lag and r > 0.9


def test_undecodable_frames_raise_one_clean_error_in_the_loader(scene) -> None:
    """What predict and train read through (FrameSource, in a worker process too): a MediaError that
    names the dataset, the episode and the validate command, with no decoder traceback."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from plug_vla.data.datamodule import FrameSource
    from plug_vla.data.validate import MediaError

    root = scene("truncated")
    ds = LeRobotDataset("t", root=root, return_uint8=True)
    src = FrameSource(ds, [CAM, "observation.state", "action"], [CAM], 0)
    assert src[0][CAM].shape == (3, scenes.SIZE, scenes.SIZE)  # episode 0 lies before the cut
    with pytest.raises(MediaError) as err:
        src[len(src) - 1]
    assert "episode 2" in str(err.value) and f"plug-vla data validate {root}" in str(err.value)
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(src, [len(src) - 1]), num_workers=1)
    with pytest.raises(MediaError) as err:
        next(iter(loader))
    assert str(err.value).startswith(f"dataset {root}:") and "Traceback" not in str(err.value)


def test_camera_shape_written_as_hwc_fails_when_the_embodiment_is_built(scene, tmp_path, capsys) -> None:
    """A YAML robot whose camera shape is copied from ``data inspect`` ((H, W, C)) is refused when the
    embodiment is built (data validate, the preflight, train), not at the first batch."""
    from plug_vla.core.contracts import ContractError
    from plug_vla.embodiments.custom import CustomEmbodiment, CustomEmbodimentConfig

    def spec(shape: list[int]) -> dict:
        return {
            "name": "scene_arm",
            "fps": scenes.FPS,
            "cameras": [{"name": "front", "key": CAM, "shape": shape}],
            "state": [{"key": "observation.state", "dim": 7}],
            "action": [{"key": "action", "dim": 7}],
        }

    hwc = [scenes.SIZE, scenes.SIZE, 3]
    with pytest.raises(ContractError, match=r"looks like \(H, W, C\).*write \[3, 32, 32\]"):
        CustomEmbodiment(CustomEmbodimentConfig(spec=spec(hwc)))
    import yaml

    from plug_vla.cli.main import main

    bad, good = tmp_path / "bad.yaml", tmp_path / "good.yaml"
    bad.write_text(yaml.safe_dump(spec(hwc)))
    good.write_text(yaml.safe_dump(spec([3, scenes.SIZE, scenes.SIZE])))
    root = str(scene("clean"))
    capsys.readouterr()
    assert main(["data", "validate", root, "--embodiment", "custom", f"spec={bad}"]) == 2
    assert "looks like (H, W, C)" in capsys.readouterr().err
    assert main(["data", "validate", root, "--embodiment", "custom", f"spec={good}", "--media", "none"]) == 0
