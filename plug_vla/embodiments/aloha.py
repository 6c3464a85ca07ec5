"""Bimanual ALOHA as LeRobot records it (``lerobot/aloha_*`` datasets, 50 fps).

``observation.state`` and ``action`` are 14-D joint positions: left arm waist, shoulder, elbow,
forearm_roll, wrist_angle, wrist_rotate, left gripper, then the same seven for the right arm.
Cameras ``cam_high``, ``cam_low``, ``cam_left_wrist``, ``cam_right_wrist`` at 480x640 (the sim
datasets have only ``top``: set ``camera_names: [top]``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from plug_vla.embodiments.base import JointSpaceConfig, JointSpaceEmbodiment


@dataclass
class AlohaConfig(JointSpaceConfig):
    camera_names: list[str] = field(
        default_factory=lambda: ["cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist"]
    )


class Aloha(JointSpaceEmbodiment):
    """Bimanual ALOHA as LeRobot records it: 14-D joint positions, 50 fps."""

    Config = AlohaConfig
    fps = 50.0
    dof = 14
    gripper_dims = (6, 13)
