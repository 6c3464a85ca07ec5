"""A robot declared entirely in YAML: encode/decode on its own LeRobot dataset, with no Python."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from plug_vla.core.config import ConfigError, bind
from plug_vla.core.contracts import ActionChunk
from plug_vla.core.registry import EMBODIMENTS
from plug_vla.data.stats import model_space_stats
from plug_vla.embodiments.base import _vec

SPEC = textwrap.dedent("""
    name: yaml_arm
    fps: 10
    cameras:
      - {name: front, key: observation.images.front, shape: [3, 16, 16]}
      - {name: wrist, key: observation.images.wrist, shape: [3, 16, 16]}
    state:
      - {key: observation.state, dim: 9, norm: mean_std, rotation: quat_xyzw, rot_start: 3}
    action:
      - {key: action, dim: 7, norm: q01_q99, rotation: quat_xyzw, rot_start: 3,
         relative_to: observation.state, relative_mode: se3, stepwise: true}
      - {key: action, dim: 1, start: 7, norm: identity}
      - {key: action.gripper, dim: 1, norm: "0/100"}
""")


def build(spec: object, **over: object):
    cls = EMBODIMENTS.get("custom")
    return cls(bind(cls.Config, {"spec": spec, "horizon": 3, **over}, where="embodiment"))


def test_yaml_embodiment_roundtrip(tmp_path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from plug_vla.data.synthetic import write_synthetic_dataset

    path = tmp_path / "arm.yaml"
    path.write_text(SPEC)
    emb = build(str(path))
    assert emb.name == "custom:yaml_arm" and emb.fps == 10.0
    assert emb.schema.state_dim == 11 and emb.schema.action_dim == 9 + 1 + 1
    assert emb.raw_action_dim == 9
    root = write_synthetic_dataset(emb, tmp_path / "ds", episodes=2, frames=10)
    ds = LeRobotDataset("t", root=root, delta_timestamps=emb.delta_timestamps(10, 3))
    want = {"action", "action.gripper", "observation.images.front", "observation.state"}
    assert want <= set(ds.meta.features)
    emb.set_stats(model_space_stats(emb, ds))
    batch = default_collate([ds[i] for i in range(len(ds))])
    obs, target = emb.encode(batch)
    obs.check(emb.schema)
    target.check(3, emb.schema.action_dim)
    out = emb.decode(ActionChunk(target.actions), {"observation.state": batch["observation.state"]})
    raw = torch.cat([batch["action"], _vec(batch["action.gripper"], 3)], -1).numpy()
    np.testing.assert_allclose(out, raw, atol=2e-4)
    # the gripper's "0/100" exception: fixed range, no data stats
    g = [k for k in emb.action_keys() if k.key == "action.gripper"][0]
    assert g.norm == "fixed" and g.fixed_range == (0.0, 100.0)
    assert target.actions[..., -1].abs().max() <= 1.0
    # the declaration travels inline: the policy directory no longer needs the YAML file
    assert isinstance(emb.config.spec, dict) and emb.config.spec["name"] == "yaml_arm"
    path.unlink()
    again = build(emb.config.spec)
    again.set_stats(json.loads(emb.stats_json()))
    state = {"observation.state": batch["observation.state"]}
    np.testing.assert_array_equal(again.decode(ActionChunk(target.actions), state), out)
    assert json.dumps(again.describe(), default=str) == json.dumps(emb.describe(), default=str)


def test_inline_spec_and_image_shape_override() -> None:
    spec = {
        "cameras": [{"name": "top", "key": "observation.images.top", "shape": [3, 480, 640]}],
        "state": [{"key": "observation.state", "dim": 6}],
        "action": [{"key": "action", "dim": 6}],
    }
    emb = build(spec, image_shapes={"top": [3, 96, 96]})
    assert emb.cameras()[0].shape == (3, 96, 96)


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        (
            {"state": [{"key": "s", "dim": 2, "nrom": "mean_std"}], "action": [{"key": "a", "dim": 1}]},
            "state\\[0\\].nrom: unknown key.*Did you mean 'norm'",
        ),
        (
            {"state": [{"key": "s", "dim": 2}], "action": [{"key": "a", "dim": 1, "norm": "median"}]},
            "action\\[0\\].norm",
        ),
        (
            {"state": [{"key": "s", "dim": 2}], "action": [{"key": "a", "dim": 2, "relative_to": "nope"}]},
            "relative_to 'nope' is not a state key",
        ),
        ({"state": [{"key": "s", "dim": 2}]}, "must declare state and action"),
        ({"state": [], "action": [], "robot": "x"}, "unknown top-level keys \\['robot'\\]"),
    ],
)
def test_spec_errors_name_the_field(spec, match) -> None:
    with pytest.raises((ConfigError, ValueError), match=match):
        build(spec)


def test_missing_spec_file_is_named(tmp_path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        build(str(tmp_path / "missing.yaml"))
