"""MuJoCo pick-the-named-cube task: the simulator behind ``plug-vla demo``.

A 6-DoF arm with a frictional two-finger gripper, two or three coloured cubes placed per seed, and
one instruction per cube ("pick up the red cube", ...). The policy sees two small cameras and a
proprioceptive state without any object information, so it has to find the named cube in the
images. Actions are absolute end-effector position targets plus a binary gripper command; the env
turns them into joint targets with damped-least-squares IK (fixed top-down gripper orientation).
"""

from __future__ import annotations

import atexit
import os
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from plug_vla.sims.base import SimEnv, StepInfo, TaskSpec
from plug_vla.sims.mujoco.expert import PickExpert

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the mujoco import

import mujoco  # noqa: E402

ASSET = Path(__file__).parent / "assets" / "demo_arm_pick.xml"
COLORS: tuple[str, ...] = ("red", "blue", "green")
ARM_JOINTS: tuple[str, ...] = tuple(f"joint_{i}" for i in range(1, 7))
STATE_NAMES: list[str] = ["eef_x", "eef_y", "eef_z", "gripper_opening", *ARM_JOINTS]
ACTION_NAMES: list[str] = ["eef_target_x", "eef_target_y", "eef_target_z", "gripper"]
# Hand axes in the world when the gripper points down: x -> -x, y (finger axis) -> +y, z -> -z.
DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
# A joint configuration near the workspace (elbow up, wrist down) that seeds the home-pose IK.
IK_SEED = np.array([0.0, 0.3, 1.6, 0.0, 1.24, 0.0])


@dataclass
class MujocoPickEnvConfig:
    """Scene, camera and episode settings. Workspace bounds are metres in the world frame."""

    image_size: int = 96  # both policy cameras, square
    render_size: int = 256  # render() frames (front camera) for videos
    max_steps: int = 100  # control steps (10 Hz) before an episode times out
    n_objects: int = 2  # cubes in the scene (2 or 3); one instruction per cube
    # Cube centres are drawn uniformly in this box, at least min_separation apart.
    object_x: tuple[float, float] = (0.30, 0.52)
    object_y: tuple[float, float] = (-0.20, 0.20)
    min_separation: float = 0.12
    object_yaw: float = 0.25  # +- radians of cube yaw (small, so top-down grasps work)
    # Home pose of the gripper (centre) and the +- jitter drawn per seed.
    home: tuple[float, float, float] = (0.28, 0.0, 0.24)
    home_jitter: tuple[float, float, float] = (0.03, 0.05, 0.03)
    # Where EEF targets are clipped to (keeps fingertips above the table).
    target_low: tuple[float, float, float] = (0.15, -0.35, 0.02)
    target_high: tuple[float, float, float] = (0.62, 0.35, 0.35)
    max_target_step: float = 0.08  # a target farther than this from the gripper is pulled closer
    lift_height: float = 0.05  # success: the cube's bottom this high above the table ...
    hold_steps: int = 2  # ... held by both fingers for this many consecutive control steps
    substeps: int = 50  # physics steps (2 ms) per control step
    ik_iterations: int = 12
    ik_damping: float = 0.02
    task_rule: str = "seed_mod"  # reset(seed) without a task: "seed_mod" (seed % n_tasks) or "hash"
    # The scripted expert (``expert()``, what ``plug-vla demo`` records) commands each phase's
    # waypoint (above the cube, the grasp point, the lift point) and lets ``max_target_step`` pace
    # the motion, so every recorded action names where the cube is. False: it interpolates its
    # own smooth path (1-2 cm per step), and actions carry the cube only as a direction of travel.
    expert_waypoints: bool = True
    # DART noise (metres, std) the recording expert adds to the executed target (labels stay clean)
    expert_noise: float = 0.03


class MujocoPickEnv(SimEnv):
    """Pick up the cube named by the instruction; see the module docstring for the layout."""

    Config: ClassVar[type] = MujocoPickEnvConfig
    embodiment: ClassVar[str] = "demo_arm"
    fps: ClassVar[float] = 10

    def __init__(self, config: MujocoPickEnvConfig | None = None) -> None:
        config = config or MujocoPickEnvConfig()
        super().__init__(config)
        if not 2 <= config.n_objects <= len(COLORS):
            raise ValueError(f"n_objects must be 2 or 3, got {config.n_objects}")
        if config.task_rule not in ("seed_mod", "hash"):
            raise ValueError(f"task_rule must be 'seed_mod' or 'hash', got {config.task_rule!r}")
        spec = mujoco.MjSpec.from_file(str(ASSET))
        for c in COLORS[config.n_objects :]:  # unused cubes leave the model entirely
            spec.delete(spec.body(f"cube_{c}"))
        # Offscreen buffers exactly as large as the frames read from them: llvmpipe pays for every
        # buffer pixel, so the policy cameras and render() get models that differ only in that.
        spec.visual.global_.offwidth = spec.visual.global_.offheight = config.image_size
        self.model = spec.compile()
        spec.visual.global_.offwidth = spec.visual.global_.offheight = config.render_size
        self._video_model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self._ik_data = mujoco.MjData(self.model)
        m = self.model
        self._arm_qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self._arm_dadr = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self._arm_range = np.array([m.jnt_range[m.joint(j).id] for j in ARM_JOINTS])
        self._arm_act = np.array([m.actuator(j).id for j in ARM_JOINTS])
        self._finger_qadr = np.array([m.jnt_qposadr[m.joint(f).id] for f in ("finger_left", "finger_right")])
        self._finger_act = np.array([m.actuator(f).id for f in ("finger_left", "finger_right")])
        self._finger_open, self._finger_closed = float(m.jnt_range[m.joint("finger_left").id][1]), 0.0
        self._site = m.site("grip").id
        self._pads = (m.geom("finger_left_pad").id, m.geom("finger_right_pad").id)
        colors = COLORS[: config.n_objects]
        self._cube_body = [m.body(f"cube_{c}").id for c in colors]
        self._cube_geom = [m.geom(f"cube_{c}").id for c in colors]
        self._cube_qadr = [m.jnt_qposadr[m.joint(f"cube_{c}").id] for c in colors]
        self._cube_half = float(m.geom_size[self._cube_geom[0]][2])
        self._cams = {"front": m.camera("front").id, "wrist": m.camera("wrist").id}
        self._renderers: dict[str, mujoco.Renderer] = {}
        weakref.finalize(self, _close_renderers, self._renderers)  # GL contexts go with the env
        self._tasks = [
            TaskSpec(i, f"pick up the {COLORS[i]} cube", config.max_steps, subtasks=("grasp", "lift"))
            for i in range(config.n_objects)
        ]
        self._task_index = 0
        self.seed = 0
        self._t = 0
        self._q_cmd = np.zeros(6)
        self._grip_cmd = 1.0
        self._lift_count = 0
        self._wrong_count = 0
        self._success = False
        self._wrong = False

    # tasks -------------------------------------------------------------------------------------
    def tasks(self) -> list[TaskSpec]:
        return list(self._tasks)

    @property
    def task(self) -> TaskSpec:
        return self._tasks[self._task_index]

    def task_for_seed(self, seed: int) -> int:
        """The task a bare ``reset(seed)`` picks (so recorders and evaluators agree)."""
        n = len(self._tasks)
        if self.config.task_rule == "seed_mod":
            return int(seed) % n
        return int(np.random.default_rng([int(seed), 7]).integers(n))

    # privileged state (for the expert and the success check, never in observations) ------------
    @property
    def target_index(self) -> int:
        return self._task_index

    def object_pos(self, index: int) -> np.ndarray:
        return self.data.xpos[self._cube_body[index]].copy()

    def eef_pos(self) -> np.ndarray:
        return self.data.site_xpos[self._site].copy()

    @property
    def cube_half(self) -> float:
        """Half the cube edge (metres); cube centres rest this high above the table."""
        return self._cube_half

    @property
    def finger_open_width(self) -> float:
        """``gripper_opening()`` with both fingers fully open."""
        return 2.0 * self._finger_open

    def gripper_opening(self) -> float:
        return float(self.data.qpos[self._finger_qadr].sum())

    def get_state(self) -> dict[str, np.ndarray]:
        """Full physics state, accepted back by ``reset(..., init_state=...)``."""
        return {"qpos": self.data.qpos.copy(), "qvel": self.data.qvel.copy()}

    # episode -----------------------------------------------------------------------------------
    def reset(self, seed: int, task: int | None = None, init_state: Any = None) -> dict[str, np.ndarray]:
        """Lay out the scene for ``seed`` (or ``init_state``) and return the first observation."""
        cfg = self.config
        self.seed = int(seed)
        self._task_index = self.task_for_seed(seed) if task is None else int(task)
        if not 0 <= self._task_index < len(self._tasks):
            raise ValueError(f"task {self._task_index} out of range (0..{len(self._tasks) - 1})")
        rng = np.random.default_rng(self.seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        home = np.array(cfg.home) + rng.uniform(-1.0, 1.0, 3) * np.array(cfg.home_jitter)
        d.qpos[self._arm_qadr] = self._ik(home, IK_SEED, iterations=100)
        d.qpos[self._finger_qadr] = self._finger_open
        for i, (xy, yaw) in enumerate(self._sample_layout(rng)):
            a = self._cube_qadr[i]
            d.qpos[a : a + 3] = (xy[0], xy[1], self._cube_half)
            d.qpos[a + 3 : a + 7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        if init_state is not None:
            st = init_state if isinstance(init_state, dict) else {"qpos": init_state}
            d.qpos[:] = np.asarray(st["qpos"], dtype=np.float64)
            d.qvel[:] = np.asarray(st.get("qvel", np.zeros(m.nv)), dtype=np.float64)
        self._q_cmd = d.qpos[self._arm_qadr].copy()
        self._grip_cmd = 1.0
        d.ctrl[self._arm_act] = self._q_cmd
        d.ctrl[self._finger_act] = self._finger_open
        mujoco.mj_forward(m, d)
        if init_state is None:
            for _ in range(cfg.substeps):  # let cubes and fingers settle before the first frame
                mujoco.mj_step(m, d)
        self._t = 0
        self._lift_count = self._wrong_count = 0
        self._success = self._wrong = False
        return self._observe()

    def _sample_layout(self, rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
        """Cube positions uniform in the workspace with a minimum pairwise distance."""
        cfg = self.config
        lo = np.array([cfg.object_x[0], cfg.object_y[0]])
        hi = np.array([cfg.object_x[1], cfg.object_y[1]])
        for _ in range(1000):
            xy = rng.uniform(lo, hi, size=(cfg.n_objects, 2))
            dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(cfg.n_objects)
            if dist.min() >= cfg.min_separation:
                break
        else:
            raise ValueError("workspace too small for n_objects at min_separation")
        yaw = rng.uniform(-cfg.object_yaw, cfg.object_yaw, cfg.n_objects)
        return [(xy[i], float(yaw[i])) for i in range(cfg.n_objects)]

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], StepInfo]:
        """Track an absolute EEF target [x, y, z] and a gripper command (< 0 close, >= 0 open)."""
        cfg = self.config
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != 4 or not np.isfinite(a).all():
            raise ValueError(f"action must be 4 finite numbers [x, y, z, gripper], got {a.tolist()}")
        m, d = self.model, self.data
        target = np.clip(a[:3], cfg.target_low, cfg.target_high)
        eef = d.site_xpos[self._site]
        delta = target - eef
        dist = float(np.linalg.norm(delta))
        if dist > cfg.max_target_step:
            target = eef + delta * (cfg.max_target_step / dist)
        q_prev = self._q_cmd
        q_new = self._ik(target, q_prev, iterations=cfg.ik_iterations)
        self._grip_cmd = 1.0 if a[3] >= 0.0 else -1.0
        d.ctrl[self._finger_act] = self._finger_open if self._grip_cmd > 0 else self._finger_closed
        ramp = max(1, cfg.substeps // 2)  # reach the new joint target halfway through the step
        for i in range(cfg.substeps):
            d.ctrl[self._arm_act] = q_prev + min(1.0, (i + 1) / ramp) * (q_new - q_prev)
            mujoco.mj_step(m, d)
        self._q_cmd = q_new
        self._t += 1
        info = self._check()
        return self._observe(), info

    def _check(self) -> StepInfo:
        """Success = the target cube lifted and pinched by both fingers for ``hold_steps`` steps."""
        cfg = self.config
        lifted = [self._lifted_and_held(i) for i in range(cfg.n_objects)]
        tgt = self._task_index
        self._lift_count = self._lift_count + 1 if lifted[tgt] else 0
        wrong = any(v for i, v in enumerate(lifted) if i != tgt)
        self._wrong_count = self._wrong_count + 1 if wrong else 0
        self._success = self._success or self._lift_count >= cfg.hold_steps
        self._wrong = self._wrong or self._wrong_count >= cfg.hold_steps
        done = self._success or self._wrong or self._t >= cfg.max_steps
        grasped = self._pinched(self._cube_geom[tgt])
        return StepInfo(
            success=self._success,
            done=done,
            subtask_progress={"grasp": grasped, "lift": bool(lifted[tgt])},
            extra={"wrong_object": self._wrong, "step": self._t, "timeout": self._t >= cfg.max_steps},
        )

    def _pinched(self, geom: int) -> bool:
        """Both finger pads touch ``geom`` (a friction grasp, not a cube resting on one finger)."""
        pairs = self.data.contact.geom[: self.data.ncon]
        with_geom = pairs[(pairs == geom).any(axis=1)]
        return all(bool((with_geom == pad).any()) for pad in self._pads)

    def _lifted_and_held(self, index: int) -> bool:
        bottom = self.data.xpos[self._cube_body[index]][2] - self._cube_half
        return bool(bottom > self.config.lift_height and self._pinched(self._cube_geom[index]))

    # kinematics --------------------------------------------------------------------------------
    def _ik(self, target: np.ndarray, q0: np.ndarray, iterations: int) -> np.ndarray:
        """Damped least squares on position + orientation (gripper down) from ``q0``; uses a scratch MjData."""
        m, d = self.model, self._ik_data
        q = np.array(q0, dtype=np.float64)
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        lam2 = self.config.ik_damping**2
        for _ in range(iterations):
            d.qpos[self._arm_qadr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            rot = d.site_xmat[self._site].reshape(3, 3)
            err = np.concatenate([target - d.site_xpos[self._site], 0.5 * np.cross(rot.T, DOWN.T).sum(0)])
            if np.abs(err).max() < 1e-5:
                break
            mujoco.mj_jacSite(m, d, jacp, jacr, self._site)
            jac = np.vstack([jacp[:, self._arm_dadr], jacr[:, self._arm_dadr]])
            dq = jac.T @ np.linalg.solve(jac @ jac.T + lam2 * np.eye(6), err)
            q = np.clip(q + np.clip(dq, -0.3, 0.3), self._arm_range[:, 0], self._arm_range[:, 1])
        return q

    # observations ------------------------------------------------------------------------------
    def _state(self) -> np.ndarray:
        d = self.data
        return np.concatenate(
            [d.site_xpos[self._site], [self.gripper_opening()], d.qpos[self._arm_qadr]]
        ).astype(np.float32)

    def _render(self, which: str, camera: str) -> np.ndarray:
        r = self._renderers.get(which)
        if r is None:
            model, side = (
                (self.model, self.config.image_size)
                if which == "policy"
                else (self._video_model, self.config.render_size)
            )
            r = self._renderers[which] = mujoco.Renderer(model, side, side)
            # mujoco registers eglTerminate with atexit on the first context; hooks run last-in
            # first-out, so this one frees our contexts before it (no EGLError at exit).
            atexit.register(_close_renderers, self._renderers)
        r.update_scene(self.data, self._cams[camera])
        return r.render().copy()

    def _camera(self, name: str) -> np.ndarray:
        return self._render("policy", name)

    def _observe(self) -> dict[str, np.ndarray]:
        return {
            "observation.images.front": self._camera("front"),
            "observation.images.wrist": self._camera("wrist"),
            "observation.state": self._state(),
        }

    def render(self) -> np.ndarray:
        return self._render("video", "front")

    def expert(self) -> PickExpert:
        return PickExpert(waypoints=self.config.expert_waypoints, noise=self.config.expert_noise)

    def lerobot_features(self) -> dict[str, dict[str, Any]]:
        s = self.config.image_size
        img = {"dtype": "video", "shape": (s, s, 3), "names": ["height", "width", "channels"]}
        return {
            "observation.images.front": dict(img),
            "observation.images.wrist": dict(img),
            "observation.state": {
                "dtype": "float32",
                "shape": (len(STATE_NAMES),),
                "names": list(STATE_NAMES),
            },
            "action": {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
        }

    def close(self) -> None:
        _close_renderers(self._renderers)


def _close_renderers(renderers: dict[str, mujoco.Renderer]) -> None:
    for r in renderers.values():
        r.close()
    renderers.clear()
