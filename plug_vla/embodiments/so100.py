"""SO-100 single arm as LeRobot records it (30 fps).

``observation.state`` and ``action`` are 6-D motor positions: shoulder_pan, shoulder_lift,
elbow_flex, wrist_flex, wrist_roll, gripper. Cameras ``top`` and ``wrist`` at 480x640 as in the
SmolVLA community datasets (``lerobot/svla_so100_*``); tutorial recordings often name them
``laptop`` / ``phone``: set ``camera_names``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from plug_vla.embodiments.base import JointSpaceConfig, JointSpaceEmbodiment


@dataclass
class SO100Config(JointSpaceConfig):
    camera_names: list[str] = field(default_factory=lambda: ["top", "wrist"])


class SO100(JointSpaceEmbodiment):
    """SO-100 single arm as LeRobot records it: 6-D motor positions, 30 fps."""

    Config = SO100Config
    fps = 30.0
    dof = 6
    gripper_dims = (5,)
