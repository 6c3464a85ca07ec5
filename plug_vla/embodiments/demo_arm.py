"""The demo arm of ``plug_vla.sims.mujoco`` (``MujocoPickEnv``), as its recorded datasets store it.

Keys: ``observation.images.front`` (fixed camera) and ``observation.images.wrist``, square RGB of
``image_size`` pixels; ``observation.state`` 10-D = gripper-centre xyz (3) + finger opening (1) + six
joint angles (6), no object information; ``action`` 4-D = absolute EEF target xyz in the world
frame (metres) + gripper command in {-1 close, +1 open}; 10 fps. The gripper dimension skips
normalization: it is already in {-1, 1} and the simulator thresholds it at 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from plug_vla.embodiments.base import CameraKey, Embodiment, EmbodimentConfig, VectorKey
from plug_vla.embodiments.transforms import NormMode

STATE_DIM = 10
ACTION_DIM = 4
GRIPPER_DIM = 3  # index of the gripper command inside the action


@dataclass
class DemoArmConfig(EmbodimentConfig):
    image_size: int = 96  # must match the simulator's / dataset's image_size
    front_key: str = "observation.images.front"
    wrist_key: str = "observation.images.wrist"
    state_key: str = "observation.state"
    action_key: str = "action"
    state_norm: NormMode = "mean_std"
    # min_max puts the EEF targets in [-1, 1] (what flow / diffusion heads expect)
    action_norm: NormMode = "min_max"
    # xyz targets as offsets from the gripper position at the chunk's first frame, one set of stats
    # per chunk step (pi0-style chunk-relative actions). Off by default: measured on the demo at
    # 1500 steps it gave 18% held-out success against 20% for absolute targets (docs: #2 notes).
    relative_actions: bool = False


class DemoArm(Embodiment):
    """The MuJoCo demo arm: front + wrist cameras, 10-D state, absolute EEF xyz target + gripper."""

    Config = DemoArmConfig
    fps = 10.0

    def cameras(self) -> Sequence[CameraKey]:
        c = self.config
        shape = (3, c.image_size, c.image_size)
        return [self.cam("front", c.front_key, shape), self.cam("wrist", c.wrist_key, shape)]

    def state_keys(self) -> Sequence[VectorKey]:
        return [VectorKey(self.config.state_key, STATE_DIM, self.config.state_norm)]

    def action_keys(self) -> Sequence[VectorKey]:
        c = self.config
        if not c.relative_actions:
            return [VectorKey(c.action_key, ACTION_DIM, c.action_norm, skip_norm_dims=(GRIPPER_DIM,))]
        return [
            VectorKey(c.action_key, 3, c.action_norm, relative_to=c.state_key, ref_start=0, stepwise=True),
            VectorKey(c.action_key, 1, "identity", start=GRIPPER_DIM),
        ]
