"""Koch v1.1 single arm as LeRobot records it (``lerobot/koch_*`` datasets, 30 fps).

``observation.state`` and ``action`` are 6-D motor positions: shoulder_pan, shoulder_lift,
elbow_flex, wrist_flex, wrist_roll, gripper. Cameras ``laptop`` and ``phone`` at 480x640.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from plug_vla.embodiments.base import JointSpaceConfig, JointSpaceEmbodiment


@dataclass
class KochConfig(JointSpaceConfig):
    camera_names: list[str] = field(default_factory=lambda: ["laptop", "phone"])


class Koch(JointSpaceEmbodiment):
    """Koch v1.1 single arm as LeRobot records it: 6-D motor positions, 30 fps."""

    Config = KochConfig
    fps = 30.0
    dof = 6
    gripper_dims = (5,)
