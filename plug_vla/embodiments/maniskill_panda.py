"""ManiSkill 3's Panda under ``pd_ee_delta_pose``, as ``plug_vla.sims.maniskill`` records it.

Keys: ``observation.images.base_camera`` (the task's fixed sensor camera, square RGB of
``image_size`` pixels, upright); ``observation.state`` 16-D = arm + finger joint positions (9) + TCP
pose in the world (position 3 + quaternion wxyz 4); ``observation.environment_state`` 3-D = the
task's goal position (PickCube's goal is hidden from the cameras; zeros for tasks without one);
``action`` 7-D = TCP position delta (3) + rotation delta as axis-angle (3), both normalized to
[-1, 1] (0.1 m / 0.1 rad), + gripper (+1 open, -1 closed); 20 fps (the control rate).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

from plug_vla.embodiments.base import CameraKey, Embodiment, EmbodimentConfig, VectorKey
from plug_vla.embodiments.transforms import NormMode

STATE_DIM = 16
GOAL_DIM = 3
ACTION_DIM = 7
GRIPPER_DIM = 6  # index of the gripper command inside the action


@dataclass
class ManiSkillPandaConfig(EmbodimentConfig):
    image_size: int = 128  # must match the simulator's / dataset's image_size
    camera_key: str = "observation.images.base_camera"
    state_key: str = "observation.state"
    goal_key: str = "observation.environment_state"
    action_key: str = "action"
    state_norm: NormMode = "mean_std"
    # the arm dims are already in [-1, 1]; min_max keeps them there for flow / diffusion heads
    action_norm: NormMode = "min_max"
    use_goal: bool = True  # false: a policy for tasks without a goal position (StackCube, PushCube)


class ManiSkillPanda(Embodiment):
    """ManiSkill 3's Panda under pd_ee_delta_pose, as plug_vla.sims.maniskill records it."""

    Config = ManiSkillPandaConfig
    fps = 20.0
    # zero motion with the gripper open (a closed gripper would be an action too)
    zero_action_fill: ClassVar[dict[int, float]] = {GRIPPER_DIM: 1.0}

    def cameras(self) -> Sequence[CameraKey]:
        s = self.config.image_size
        return [self.cam("base_camera", self.config.camera_key, (3, s, s))]

    def state_keys(self) -> Sequence[VectorKey]:
        c = self.config
        keys = [VectorKey(c.state_key, STATE_DIM, c.state_norm)]
        if c.use_goal:
            # identity: metres are already O(0.1), and goal-less tasks hold constant zeros (no variance)
            keys.append(VectorKey(c.goal_key, GOAL_DIM, "identity"))
        return keys

    def action_keys(self) -> Sequence[VectorKey]:
        c = self.config
        return [VectorKey(c.action_key, ACTION_DIM, c.action_norm, skip_norm_dims=(GRIPPER_DIM,))]
