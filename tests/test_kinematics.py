"""Pinocchio FK of the Panda URDF (example-robot-data) equals MuJoCo's pose of the same model."""

from __future__ import annotations

import re

import numpy as np
import pytest

from plug_vla.embodiments.kinematics import PANDA_ARM_JOINTS, Kinematics, panda_urdf_path

FRAMES = (
    "panda_link2",
    "panda_link5",
    "panda_link7",
    "panda_link8",
    "panda_hand",
    "panda_hand_tcp",
    "panda_leftfinger",
)


def mujoco_panda():
    """The same URDF in MuJoCo: kinematic tree only (meshes stripped), fixed links kept as bodies."""
    import mujoco

    text = panda_urdf_path().read_text()
    text = re.sub(r"<visual>.*?</visual>|<collision>.*?</collision>", "", text, flags=re.S)
    compiler = '<mujoco><compiler fusestatic="false" discardvisual="true"/></mujoco>'
    text = re.sub(r"(<robot[^>]*>)", r"\1" + compiler, text, count=1)
    model = mujoco.MjModel.from_xml_string(text)
    return mujoco, model, mujoco.MjData(model)


def test_pinocchio_matches_mujoco_over_random_configurations() -> None:
    kin = Kinematics.panda(with_fingers=True)
    mj, model, data = mujoco_panda()
    rng = np.random.default_rng(0)
    for _ in range(100):
        q = rng.uniform(kin.lower, kin.upper)
        for j, name in enumerate(kin.joints):
            data.qpos[model.joint(name).qposadr[0]] = q[j]
        mj.mj_kinematics(model, data)
        for frame in FRAMES:
            pos, rot = kin.fk(q, frame)
            body = model.body(frame).id
            np.testing.assert_allclose(pos, data.xpos[body], atol=1e-6, rtol=0)
            np.testing.assert_allclose(rot, data.xmat[body].reshape(3, 3), atol=1e-6, rtol=0)


def test_batched_fk_and_eef_pose() -> None:
    kin = Kinematics.panda()
    assert kin.joints == PANDA_ARM_JOINTS and kin.dof == 7
    q = np.random.default_rng(1).uniform(kin.lower, kin.upper, size=(4, 5, 7))
    pos, rot = kin.fk(q)
    assert pos.shape == (4, 5, 3) and rot.shape == (4, 5, 3, 3)
    p0, r0 = kin.fk(q[2, 3])
    np.testing.assert_allclose(pos[2, 3], p0)
    pose = kin.eef_pose(q, "quat_xyzw")
    assert pose.shape == (4, 5, 7)
    np.testing.assert_allclose(np.linalg.norm(pose[..., 3:], axis=-1), 1.0, atol=1e-9)
    assert kin.within_limits(q).all() and not kin.within_limits(kin.upper + 0.1)


def test_unknown_frame_and_joint_are_named() -> None:
    with pytest.raises(ValueError, match="no frame 'gripper'"):
        Kinematics(panda_urdf_path(), "gripper")
    with pytest.raises(ValueError, match="panda_joint9"):
        Kinematics(panda_urdf_path(), "panda_hand", joints=["panda_joint9"])


def test_embodiment_derives_an_eef_state_from_joints() -> None:
    """A recipe that asks for an EEF state on a joint-space robot gets FK of its joints, in encode too."""
    import math

    import torch

    from plug_vla.embodiments.base import EefFromJoints
    from plug_vla.embodiments.kinematics import urdf_path
    from plug_vla.embodiments.so100 import SO100

    arm = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll"]
    cfg = SO100.Config(
        eef_from_joints=EefFromJoints(
            frame="gripper", urdf="so100", joint_names=arm, joint_dims=[0, 1, 2, 3, 4], scale=math.pi / 180
        )
    )
    emb = SO100(cfg)
    assert [k.key for k in emb.state_keys()] == ["observation.state", "observation.eef_pose"]
    assert emb.schema.state_dim == 6 + 3 + 6 and "observation.eef_pose" not in emb.dataset_keys()
    q_deg = np.random.default_rng(2).uniform(-60, 60, size=(5, 6))
    got = emb.derive({"observation.state": torch.as_tensor(q_deg)})["observation.eef_pose"]
    want = Kinematics(urdf_path("so100"), "gripper", arm).eef_pose(np.deg2rad(q_deg[:, :5]))
    np.testing.assert_allclose(got.numpy(), want, atol=1e-5)
