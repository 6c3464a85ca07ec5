"""Per embodiment: dataset -> encode -> decode returns the dataset's actions (one definition, mirrored)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from plug_vla.core.contracts import ActionChunk
from plug_vla.core.registry import EMBODIMENTS
from plug_vla.data.stats import model_space_stats
from plug_vla.embodiments.base import EefFromJoints, _vec

from .conftest import HORIZON, SKIP, tiny

NAMES = [n for n in EMBODIMENTS.names() if n not in SKIP]
SO100_ARM = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll"]
EEF = EefFromJoints(
    frame="gripper", urdf="so100", joint_names=SO100_ARM, joint_dims=[0, 1, 2, 3, 4], scale=math.pi / 180
)  # LeRobot's SO-100 positions in degrees
VARIANTS = [(n, {}) for n in NAMES] + [
    ("aloha", {"relative_actions": True}),
    ("so100", {"eef_from_joints": EEF}),
    ("so100", {"relative_actions": True, "norm": "q01_q99"}),
    ("r1pro_eef_torso", {"relative_pose": False, "relative_torso": False, "stepwise_action_norm": False}),
    ("libero_franka", {"state_rotation_6d": False, "action_norm": "min_max"}),
]


def test_builtin_embodiments_are_registered() -> None:
    builtin = {"libero_franka", "r1pro_eef_torso", "aloha", "so100", "koch", "custom"}
    assert builtin <= set(EMBODIMENTS.names())


def _load(root, emb):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    meta_fps = LeRobotDataset("t", root=root).fps
    return LeRobotDataset("t", root=root, delta_timestamps=emb.delta_timestamps(meta_fps, HORIZON))


def _raw_actions(emb, batch):
    return torch.cat([_vec(batch[k.key], 3)[..., k.start : k.start + k.dim] for k in emb.action_keys()], -1)


IDS = [f"{n}-{'-'.join(o) or 'default'}" for n, o in VARIANTS]


@pytest.mark.parametrize(("name", "over"), VARIANTS, ids=IDS)
def test_encode_decode_roundtrip_on_lerobot_dataset(name, over, dataset_for) -> None:
    emb = tiny(name, **over)
    ds = _load(dataset_for(emb, f"{name}-{'-'.join(over)}"), emb)
    emb.set_stats(model_space_stats(emb, ds, horizon=HORIZON))
    batch = default_collate([ds[i] for i in range(len(ds))])
    obs, target = emb.encode(batch)
    obs.check(emb.schema)
    target.check(HORIZON, emb.schema.action_dim)
    assert torch.isfinite(target.actions).all() and torch.isfinite(obs.state).all()
    assert target.is_pad.any()  # chunks run past the episode ends
    for c in emb.cameras():
        assert obs.images[c.name].dtype == torch.uint8
    state_raw = {k: batch[k] for k in emb.vector_keys() if k in {s.key for s in emb.state_keys()}}
    decoded = emb.decode(ActionChunk(target.actions), state_raw)
    raw = _raw_actions(emb, batch).numpy()
    assert decoded.shape == raw.shape == (len(ds), HORIZON, emb.raw_action_dim)
    np.testing.assert_allclose(decoded, raw, atol=2e-4, rtol=1e-4)

    # a saved policy directory holds only the model-space stats: the rebuilt embodiment decodes the same
    again = tiny(name, **over)
    again.set_stats(json.loads(emb.stats_json()))
    np.testing.assert_array_equal(again.decode(ActionChunk(target.actions), state_raw), decoded)


@pytest.mark.parametrize("name", NAMES)
def test_encode_env_matches_dataset_encode(name, dataset_for) -> None:
    """A robot observation (HWC uint8 frames, no batch dim) encodes like the dataset row it came from."""
    emb = tiny(name)
    ds = _load(dataset_for(emb, f"{name}-"), emb)
    emb.set_stats(model_space_stats(emb, ds, horizon=HORIZON))
    item = ds[3]
    obs_ds, _ = emb.encode(default_collate([item]))
    raw = {}
    for c in emb.cameras():
        hwc = (item[c.key] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
        raw[c.key] = hwc[::-1, ::-1] if c.flip else hwc  # what the simulator renders
    for k in emb.state_keys():
        raw[k.key] = item[k.key].numpy()
    obs_env = emb.encode_env(raw, "pick up the cube")
    torch.testing.assert_close(obs_env.state, obs_ds.state)
    for c in emb.cameras():
        torch.testing.assert_close(obs_env.images[c.name], obs_ds.images[c.name])
    assert obs_env.instruction == ("pick up the cube",)


def test_padding_to_a_shared_action_dim(dataset_for) -> None:
    emb = tiny("so100", pad_action_dim=32, pad_state_dim=16)
    ds = _load(dataset_for(emb, "so100-pad"), emb)
    emb.set_stats(model_space_stats(emb, ds, horizon=HORIZON))
    batch = default_collate([ds[i] for i in range(6)])
    obs, target = emb.encode(batch)
    assert obs.state.shape == (6, 16) and target.actions.shape == (6, HORIZON, 32)
    assert target.dim_mask is not None and target.dim_mask[:, :6].all() and not target.dim_mask[:, 6:].any()
    assert (target.actions[..., 6:] == 0).all()
    chunk = target.actions.clone()
    chunk[..., 6:] = 123.0  # whatever a head puts in padded dims never reaches the robot
    np.testing.assert_allclose(emb.decode(ActionChunk(chunk)), _raw_actions(emb, batch).numpy(), atol=1e-4)


def test_model_space_keys_refuse_raw_dataset_stats(dataset_for) -> None:
    """meta/stats.json describes raw quaternions / absolute poses: using it would silently mis-normalize."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from plug_vla.embodiments.transforms import StatsError

    emb = tiny("r1pro_eef_torso")
    ds = LeRobotDataset("t", root=dataset_for(emb, "r1pro_eef_torso-"))
    with pytest.raises(StatsError, match="model-space stats"):
        emb.set_stats(ds.meta.stats)
    plain = tiny("koch")
    plain.set_stats(LeRobotDataset("t", root=dataset_for(plain, "koch-")).meta.stats)  # raw stats: fine here


def test_r1pro_schema_follows_galaxea_eef_torso() -> None:
    from plug_vla.embodiments.r1pro_eef_torso import R1ProEefTorso

    emb = R1ProEefTorso(R1ProEefTorso.Config())
    assert [c.name for c in emb.cameras()] == ["head_rgb", "left_wrist_rgb", "right_wrist_rgb"]
    assert [c.shape for c in emb.cameras()] == [(3, 360, 640), (3, 480, 640), (3, 480, 640)]
    assert [(k.key.split(".")[-1], k.dim, k.model_dim) for k in emb.action_keys()] == [
        ("left_ee_pose", 7, 9),
        ("left_gripper", 1, 1),
        ("right_ee_pose", 7, 9),
        ("right_gripper", 1, 1),
        ("torso", 4, 4),
    ]
    assert emb.schema.action_dim == emb.schema.state_dim == 24 and emb.config.horizon == 32
    grippers = [k for k in emb.action_keys() if "gripper" in k.key]
    assert all(k.norm == "fixed" and k.fixed_range == (0.0, 100.0) for k in grippers)
