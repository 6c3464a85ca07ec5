"""Galaxea R1 Pro, end-effector + torso control (GalaxeaVLA ``configs/data/r1pro/eef_torso.yaml``).

Cameras: ``head_rgb`` (3x360x640) and ``left_wrist_rgb`` / ``right_wrist_rgb`` (3x480x640), under
``observation.images.<name>``. State and action are per-part features as Galaxea's LeRobot datasets
store them (``observation.state.<part>``, ``action.<part>``), in this order: ``left_ee_pose`` (7:
xyz + quaternion xyzw -> 9 with the rotation as 6D), ``left_gripper`` (1), ``right_ee_pose`` (7 -> 9),
``right_gripper`` (1), ``torso`` (4): 24 model dims each.

GalaxeaVLA's processor for this schema, mirrored here: actions relative to the current state
(``RelativePoseTransform``: T_state^-1 T_action for both poses; ``RelativeJointTransform``: torso
minus state), poses to 6D, min/max normalization with one set of stats per chunk step
(``use_stepwise_action_norm``), and the grippers' "0/100" exception: a fixed 0..100 range mapped to
[-1, 1] instead of data stats. Chunks of 32 actions (``action_size: 32``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from plug_vla.embodiments.base import CameraKey, Embodiment, EmbodimentConfig, VectorKey
from plug_vla.embodiments.transforms import NormMode

ARMS = ("left", "right")


@dataclass
class R1ProEefTorsoConfig(EmbodimentConfig):
    horizon: int | None = 32
    image_prefix: str = "observation.images."
    state_prefix: str = "observation.state."
    action_prefix: str = "action."
    norm: NormMode = "min_max"
    gripper_range: tuple[float, float] = (0.0, 100.0)
    relative_pose: bool = True  # eef pose actions relative to the current eef pose (SE(3))
    relative_torso: bool = True  # torso actions as offsets from the current torso joints
    stepwise_action_norm: bool = True


class R1ProEefTorso(Embodiment):
    Config = R1ProEefTorsoConfig

    def cameras(self) -> Sequence[CameraKey]:
        p = self.config.image_prefix
        return [
            self.cam("head_rgb", f"{p}head_rgb", (3, 360, 640)),
            self.cam("left_wrist_rgb", f"{p}left_wrist_rgb", (3, 480, 640)),
            self.cam("right_wrist_rgb", f"{p}right_wrist_rgb", (3, 480, 640)),
        ]

    def _parts(self, prefix: str, action: bool) -> list[VectorKey]:
        c, sp = self.config, self.config.state_prefix
        step = action and c.stepwise_action_norm
        grip = tuple(float(v) for v in c.gripper_range)
        keys: list[VectorKey] = []
        for arm in ARMS:
            rel = f"{sp}{arm}_ee_pose" if action and c.relative_pose else None
            keys.append(
                VectorKey(
                    f"{prefix}{arm}_ee_pose",
                    7,
                    c.norm,
                    rotation="quat_xyzw",
                    rot_start=3,
                    relative_to=rel,
                    relative_mode="se3",
                    stepwise=step,
                )
            )
            keys.append(VectorKey(f"{prefix}{arm}_gripper", 1, "fixed", fixed_range=grip))
        rel = f"{sp}torso" if action and c.relative_torso else None
        keys.append(VectorKey(f"{prefix}torso", 4, c.norm, relative_to=rel, stepwise=step))
        return keys

    def state_keys(self) -> Sequence[VectorKey]:
        return self._parts(self.config.state_prefix, action=False)

    def action_keys(self) -> Sequence[VectorKey]:
        return self._parts(self.config.action_prefix, action=True)
