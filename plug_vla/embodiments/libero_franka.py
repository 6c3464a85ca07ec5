"""LIBERO's Franka Panda as the LeRobot LIBERO datasets record it.

Keys follow the converted LIBERO datasets (``*_no_noops_lerobot``, StarVLA's and openpi's source):
``observation.images.image`` (agentview) and ``observation.images.wrist_image``, 256x256 RGB;
``observation.state`` 8-D = eef position (3) + eef axis-angle (3) + gripper finger qpos (2);
``action`` 7-D = delta eef position (3) + delta axis-angle (3) + gripper (-1 open, +1 close); 10 fps.
HuggingFaceVLA/libero names the wrist camera ``observation.images.image2``: set ``wrist_key``.

The gripper action's convention differs between public LIBERO datasets (``plug_vla.embodiments.gripper``):
``gripper_convention`` declares the data's (openpi's / ours: ``open_neg1_close_pos1``; StarVLA's IPEC
data: ``open_1_close_0``), ``plug-vla data validate`` checks it against the stored values, and
``to_command`` maps the policy's gripper to LIBERO's -1 open / +1 close for evaluation. ``state_key:
null`` declares a policy that reads no state (StarVLA's QwenOFT: its client sends none).

The datasets hold upright frames, while LIBERO renders both cameras upside down; ``flip`` therefore
rotates simulator frames by 180 degrees in ``encode_env`` (``img[::-1, ::-1]``, as every LIBERO
eval client does). A dataset recorded from raw renders sets ``dataset_upright: false``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from plug_vla.embodiments.base import CameraKey, Embodiment, EmbodimentConfig, VectorKey
from plug_vla.embodiments.gripper import GripperConvention, GripperDecl, to_open_neg1_close_pos1
from plug_vla.embodiments.transforms import NormMode


@dataclass
class LiberoFrankaConfig(EmbodimentConfig):
    image_key: str = "observation.images.image"
    wrist_key: str = "observation.images.wrist_image"
    state_key: str | None = "observation.state"  # None: the policy reads no state
    action_key: str = "action"
    dataset_upright: bool = True
    state_norm: NormMode = "mean_std"
    action_norm: NormMode = "mean_std"
    # the eef orientation (axis-angle) enters the model as 6D; false keeps the raw 3 dims
    state_rotation_6d: bool = True
    # the gripper action is already in {-1, 1}: leave it unnormalized (binary exception)
    binary_gripper: bool = True
    # what the dataset's gripper action means (gripper.py): LIBERO's -1 open / +1 close, or the
    # 1 open / 0 close of StarVLA's IPEC-COMMUNITY LIBERO data (binarized for LIBERO at evaluation)
    gripper_convention: GripperConvention = "open_neg1_close_pos1"


class LiberoFranka(Embodiment):
    """LIBERO's Franka Panda as the LeRobot LIBERO datasets record it (eef pose + gripper)."""

    Config = LiberoFrankaConfig
    fps = 10.0

    def cameras(self) -> Sequence[CameraKey]:
        c = self.config
        flip_ds = not c.dataset_upright
        return [
            self.cam("image", c.image_key, (3, 256, 256), flip=True, flip_dataset=flip_ds),
            self.cam("wrist_image", c.wrist_key, (3, 256, 256), flip=True, flip_dataset=flip_ds),
        ]

    def state_keys(self) -> Sequence[VectorKey]:
        c = self.config
        if c.state_key is None:
            return []
        rot = "axis_angle" if c.state_rotation_6d else None
        return [VectorKey(c.state_key, 8, c.state_norm, rotation=rot, rot_start=3)]

    def action_keys(self) -> Sequence[VectorKey]:
        c = self.config
        grip_norm: NormMode = "identity" if c.binary_gripper else c.action_norm
        return [
            VectorKey(c.action_key, 6, c.action_norm, start=0),
            VectorKey(c.action_key, 1, grip_norm, start=6),
        ]

    def grippers(self) -> Sequence[GripperDecl]:
        return [GripperDecl(self.config.action_key, 6, self.config.gripper_convention, "gripper_convention")]

    def to_command(self, actions: np.ndarray) -> np.ndarray:
        """Dataset-layout actions (..., 7) -> LIBERO's command: the gripper as -1 open / +1 close."""
        out = np.array(actions, dtype=np.float32, copy=True)
        out[..., 6] = to_open_neg1_close_pos1(out[..., 6], self.config.gripper_convention)
        return out
