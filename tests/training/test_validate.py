"""``plug-vla validate`` and ``plug-vla train`` go through one check (``validate.check_recipe``):
what one refuses the other refuses with the same message, before any dataset is opened."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml

from plug_vla.core.config import ConfigError
from plug_vla.core.contracts import ContractError


def _cfg(ds: Path, tmp_path: Path, *overrides: str) -> dict[str, Any]:
    from plug_vla.compose.recipes import compose_recipe, resolve

    return resolve(
        compose_recipe(
            "demo/pick",
            [
                f"++data.datasets=[{{root: '{ds}', repo_id: local/demo_pick}}]",
                f"++run.dir='{tmp_path / 'run'}'",
                "backbone.preset=tiny",
                *overrides,
            ],
        )
    )


def _both_refuse(cfg: dict[str, Any], err: type[Exception]) -> str:
    """validate and train's prepare raise the same error, and train writes nothing."""
    from plug_vla.training.train import prepare
    from plug_vla.training.validate import validate_recipe

    with pytest.raises(err) as v:
        validate_recipe(cfg)
    with pytest.raises(err) as t:
        prepare(cfg)
    assert str(v.value) == str(t.value)
    assert not Path(cfg["run"]["dir"]).exists()
    return str(v.value)


def test_unknown_top_level_key_refused_by_both_naming_the_section(
    tiny_demo_dataset: Path, tmp_path: Path
) -> None:
    msg = _both_refuse(_cfg(tiny_demo_dataset, tmp_path, "model.batch_size=4"), ConfigError)
    assert msg.startswith("model.batch_size: unknown top-level recipe key 'model'")
    assert "Did you mean data.batch_size?" in msg
    # a key with no field of that name anywhere: the closest top-level key
    msg = _both_refuse(_cfg(tiny_demo_dataset, tmp_path, "+trainr.foo=1"), ConfigError)
    assert "trainr.foo: unknown top-level recipe key 'trainr'. Did you mean 'trainer'?" in msg


def _spec(tmp_path: Path, cameras: list[dict[str, Any]]) -> str:
    path = tmp_path / "robot.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "name": "my_arm",
                "cameras": cameras,
                "state": [{"key": "observation.state", "dim": 10}],
                "action": [{"key": "action", "dim": 4}],
            }
        )
    )
    return str(path)


def test_hwc_camera_shape_in_a_yaml_robot_refused_by_both(tiny_demo_dataset: Path, tmp_path: Path) -> None:
    """(H, W, C), as `data inspect` prints it, is caught before training, with the (C, H, W) to write."""
    cams = [{"name": "front", "key": "observation.images.front", "shape": [96, 96, 3]}]
    cfg = _cfg(tiny_demo_dataset, tmp_path)
    cfg["embodiment"] = {"name": "custom", "spec": _spec(tmp_path, cams)}
    msg = _both_refuse(cfg, ContractError)
    assert "camera 'front' shape [96, 96, 3] looks like (H, W, C)" in msg and "write [3, 96, 96]" in msg


def test_sim_eval_with_a_custom_robot_names_the_key_the_sim_lacks(
    tiny_demo_dataset: Path, tmp_path: Path
) -> None:
    from plug_vla.training.validate import validate_recipe

    ok = validate_recipe(_cfg(tiny_demo_dataset, tmp_path, "eval.every_n_steps=5"))  # demo_arm + mujoco
    assert any(line.startswith("sim") and "every key it emits checked" in line for line in ok), ok
    cams = [
        {"name": "front", "key": "observation.images.front", "shape": [3, 96, 96]},
        {"name": "top", "key": "observation.images.top", "shape": [3, 96, 96]},
    ]
    cfg = _cfg(tiny_demo_dataset, tmp_path, "eval.every_n_steps=5")
    cfg["embodiment"] = {"name": "custom", "spec": _spec(tmp_path, cams)}
    msg = _both_refuse(cfg, ConfigError)
    assert "sim 'mujoco' cannot feed embodiment custom:my_arm" in msg
    assert "camera key 'observation.images.top' (slot 'top'): sim 'mujoco' does not provide it" in msg
    assert "observation.images.front" not in msg.split("its cameras:")[0]  # the key it has is not blamed
    cfg["eval"]["every_n_steps"] = 0  # no in-training evaluation: no sim check; validate, like train's
    with pytest.raises(ContractError, match=r"dataset local/demo_pick: camera key 'observation.images.top'"):
        validate_recipe(cfg)  # preflight, then finds the camera missing from the dataset on disk
