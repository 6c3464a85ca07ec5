"""Forward kinematics with pinocchio for joint-space robots.

Used where a recipe wants an end-effector state from joint data (``eef_pose``) and by the safety
filter to check joint-space commands against a Cartesian workspace box. Only the kinematic tree is
loaded (no meshes), so any URDF works without its mesh packages. The Panda URDF comes from the
``example-robot-data`` package (``panda_urdf_path``).
"""

from __future__ import annotations

from collections.abc import Sequence
from importlib import metadata
from pathlib import Path

import numpy as np
import pinocchio as pin
import torch

from plug_vla.embodiments.transforms import RotationRepr, from_matrix

PANDA_ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))


def example_robot_data_dir() -> Path:
    """``share/example-robot-data/robots`` of the installed example-robot-data distribution."""
    dist = metadata.distribution("example-robot-data")
    for f in dist.files or ():
        parts = Path(str(f)).parts
        if "example-robot-data" in parts and "robots" in parts:
            i = parts.index("robots")
            return Path(str(dist.locate_file(Path(*parts[: i + 1]))))
    raise FileNotFoundError("example-robot-data is installed but ships no robots/ folder")


URDFS = {  # short names for URDFs shipped by example-robot-data
    "panda": "panda_description/urdf/panda.urdf",
    "so100": "so_arm_description/urdf/so100.urdf",
    "so101": "so_arm_description/urdf/so101.urdf",
}


def urdf_path(name_or_path: str | Path) -> Path:
    """``panda`` / ``so100`` / ``so101`` (example-robot-data) or a URDF file path."""
    rel = URDFS.get(str(name_or_path))
    path = example_robot_data_dir() / rel if rel else Path(name_or_path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"no URDF at {path} (short names: {', '.join(URDFS)})")
    return path


def panda_urdf_path() -> Path:
    return urdf_path("panda")


class Kinematics:
    """FK of one kinematic chain: joint positions (any leading batch dims) -> frame poses.

    joints: the joints a command vector holds, in its order (default: every 1-dof joint of the
    model in pinocchio's order). Joints not listed stay at ``rest`` (default: the model's neutral).
    """

    def __init__(
        self,
        urdf: str | Path,
        ee_frame: str,
        joints: Sequence[str] | None = None,
        rest: Sequence[float] | None = None,
    ) -> None:
        self.urdf = Path(urdf)
        self.model = pin.buildModelFromUrdf(str(self.urdf))
        self.data = self.model.createData()
        names = [self.model.names[i] for i in range(1, self.model.njoints)]
        one_dof = [n for n in names if self.model.joints[self.model.getJointId(n)].nq == 1]
        self.joints = tuple(joints) if joints is not None else tuple(one_dof)
        unknown = [j for j in self.joints if j not in one_dof]
        if unknown:
            raise ValueError(
                f"{self.urdf.name}: joints {unknown} are not 1-dof joints of the model ({one_dof})"
            )
        self.q_index = np.array([self.model.joints[self.model.getJointId(j)].idx_q for j in self.joints])
        self.rest = pin.neutral(self.model) if rest is None else np.asarray(rest, dtype=np.float64)
        if self.rest.shape != (self.model.nq,):
            raise ValueError(f"rest must have {self.model.nq} values, got {self.rest.shape}")
        self.ee_frame = ee_frame
        self.ee_id = self._frame_id(ee_frame)
        lo, hi = self.model.lowerPositionLimit, self.model.upperPositionLimit
        self.lower, self.upper = lo[self.q_index].copy(), hi[self.q_index].copy()

    @classmethod
    def panda(cls, ee_frame: str = "panda_hand_tcp", with_fingers: bool = False) -> Kinematics:
        joints = PANDA_ARM_JOINTS + (("panda_finger_joint1", "panda_finger_joint2") if with_fingers else ())
        return cls(panda_urdf_path(), ee_frame, joints)

    @property
    def dof(self) -> int:
        return len(self.joints)

    def _frame_id(self, name: str) -> int:
        """A link (BODY) frame first: URDFs often name a joint and its child link alike."""
        if self.model.existFrame(name, pin.FrameType.BODY):
            return int(self.model.getFrameId(name, pin.FrameType.BODY))
        if not self.model.existFrame(name):
            frames = [f.name for f in self.model.frames]
            raise ValueError(f"{self.urdf.name}: no frame {name!r}; frames: {frames}")
        return int(self.model.getFrameId(name))

    def full_q(self, q: np.ndarray) -> np.ndarray:
        """A command vector (``dof`` values) -> the model's full configuration."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape[-1] != self.dof:
            raise ValueError(
                f"expected {self.dof} joint values ({', '.join(self.joints)}), got {q.shape[-1]}"
            )
        full = np.broadcast_to(self.rest, (*q.shape[:-1], self.model.nq)).copy()
        full[..., self.q_index] = q
        return full

    def fk(self, q: np.ndarray, frame: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Joint values (..., dof) -> frame position (..., 3) and rotation matrix (..., 3, 3) in the base."""
        fid = self.ee_id if frame is None else self._frame_id(frame)
        full = self.full_q(q)
        flat = full.reshape(-1, self.model.nq)
        pos = np.empty((len(flat), 3))
        rot = np.empty((len(flat), 3, 3))
        for i, qi in enumerate(flat):
            pin.forwardKinematics(self.model, self.data, qi)
            m = pin.updateFramePlacement(self.model, self.data, fid)
            pos[i], rot[i] = m.translation, m.rotation
        lead = full.shape[:-1]
        return pos.reshape(*lead, 3), rot.reshape(*lead, 3, 3)

    def eef_pose(self, q: np.ndarray, rotation: RotationRepr = "quat_xyzw") -> np.ndarray:
        """Joint values (..., dof) -> end-effector pose (..., 3 + rotation dims): xyz then the rotation."""
        pos, rot = self.fk(q)
        r = from_matrix(torch.as_tensor(rot), rotation).numpy()
        return np.concatenate([pos, r], -1)

    def within_limits(self, q: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(..., dof) -> (...,) bool: every joint inside the URDF's position limits (minus a margin)."""
        q = np.asarray(q, dtype=np.float64)
        return ((q >= self.lower + margin) & (q <= self.upper - margin)).all(-1)
