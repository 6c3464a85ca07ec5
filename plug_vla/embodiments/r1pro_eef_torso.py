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

``convention: g0tiny`` is exactly what G0Tiny (GalaxeaVLA 55d09c8) was trained with, so an imported
G0Tiny checkpoint reads and writes the same numbers: 6D as the first two ROWS of R (pytorch3d's
layout; the default here is columns), q01/q99 -> [-1, 1] computed as GalaxeaVLA's LinearNormalizer
(``q01_q99_galaxea``: a dim whose range is < 1e-4 gets scale 1 and offset -lo), stepwise (32 x dim)
action stats and global state stats, the fixed 0/100 range for the ACTION grippers only (the state
grippers keep their q01/q99 stats). The order of the transforms is GalaxeaVLA's: relative pose
``inv(T_state) @ T_action`` and relative torso first, then 6D of the action and state poses, then
normalization, concatenated to 24 dims; decode runs them backwards with the current state.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from plug_vla.embodiments.base import CameraKey, Embodiment, EmbodimentConfig, VectorKey
from plug_vla.embodiments.transforms import NormMode, Rot6DLayout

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
    rot6d: Rot6DLayout = "columns"  # which two vectors of R the 6D holds ("rows": GalaxeaVLA)
    state_gripper_norm: NormMode | None = None  # None: the fixed gripper_range, as the action grippers
    # "g0tiny": G0Tiny's conventions (module docstring); overrides norm, rot6d and the gripper modes
    convention: Literal["plug_vla", "g0tiny"] = "plug_vla"

    def __post_init__(self) -> None:
        if self.convention == "g0tiny":
            self.norm = "q01_q99_galaxea"
            self.rot6d = "rows"
            self.state_gripper_norm = "q01_q99_galaxea"
            self.stepwise_action_norm = True


class R1ProEefTorso(Embodiment):
    """Galaxea R1 Pro under end-effector + torso control: three cameras, two arms, torso."""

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
        fixed = "fixed_galaxea" if c.convention == "g0tiny" else "fixed"
        grip_norm = fixed if action or c.state_gripper_norm is None else c.state_gripper_norm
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
                    rot6d=c.rot6d,
                )
            )
            keys.append(VectorKey(f"{prefix}{arm}_gripper", 1, grip_norm, fixed_range=grip))
        rel = f"{sp}torso" if action and c.relative_torso else None
        keys.append(VectorKey(f"{prefix}torso", 4, c.norm, relative_to=rel, stepwise=step))
        return keys

    def state_keys(self) -> Sequence[VectorKey]:
        return self._parts(self.config.state_prefix, action=False)

    def action_keys(self) -> Sequence[VectorKey]:
        return self._parts(self.config.action_prefix, action=True)
