"""ManiSkill 3 tabletop tasks that need no asset downloads, behind the ``SimEnv`` contract.

One gymnasium env per task (``PickCube-v1``, ``StackCube-v1``, ``PushCube-v1``), built on first use
and kept: a build takes 10-25 s on the CPU machines. ``sim_backend`` is ``"cpu"`` here and ``"gpu"``
where SAPIEN finds CUDA; either way the env holds one scene and this class strips the batch dim.
Control mode ``pd_ee_delta_pose`` (so experts can turn the gripper to a cube's yaw); observations
use ``maniskill_panda``'s keys: one small RGB sensor camera, proprioception + TCP pose, and the
task's goal position (PickCube hides its goal from the cameras). ``cameras: false`` switches to
the state-only obs mode (about 10x faster) for expert evaluation.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from plug_vla.core.config import ConfigError
from plug_vla.embodiments.maniskill_panda import ACTION_DIM, GOAL_DIM, STATE_DIM
from plug_vla.sims.base import SimEnv, StepInfo, TaskSpec

IMAGE_KEY = "observation.images.base_camera"
STATE_KEY = "observation.state"
GOAL_KEY = "observation.environment_state"
STATE_NAMES: list[str] = [
    *(f"joint_{i}" for i in range(1, 8)),
    "finger_1",
    "finger_2",
    "tcp_x",
    "tcp_y",
    "tcp_z",
    "tcp_qw",
    "tcp_qx",
    "tcp_qy",
    "tcp_qz",
]
GOAL_NAMES: list[str] = ["goal_x", "goal_y", "goal_z"]
ACTION_NAMES: list[str] = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
CONTROL_MODE = "pd_ee_delta_pose"


@dataclass(frozen=True)
class ManiSkillTask:
    """What ManiSkill does not say about a task: an instruction and which info flags are subtasks."""

    instruction: str
    subtasks: dict[str, str]  # our subtask name -> key of ManiSkill's evaluate() dict
    goal: str | None = None  # attribute of the env whose pose is the goal position


TASKS: dict[str, ManiSkillTask] = {
    "PickCube-v1": ManiSkillTask(
        "pick up the red cube and move it to the goal",
        {"grasp": "is_grasped", "place": "is_obj_placed"},
        goal="goal_site",
    ),
    "StackCube-v1": ManiSkillTask(
        "stack the red cube on the green cube", {"grasp": "is_cubeA_grasped", "stack": "is_cubeA_on_cubeB"}
    ),
    "PushCube-v1": ManiSkillTask("push the blue cube into the goal region", {}, goal="goal_region"),
}


def rendering_available() -> tuple[bool, str]:
    """Whether SAPIEN finds a rendering device (it needs Mesa >= 25 on the CPU machines)."""
    try:
        import sapien

        sapien.render.RenderSystem()
    except Exception as e:  # noqa: BLE001 - SAPIEN raises plain RuntimeError
        return False, f"{type(e).__name__}: {e}"
    return True, ""


@dataclass
class ManiSkillEnvConfig:
    tasks: list[str] = field(default_factory=lambda: ["PickCube-v1", "StackCube-v1"])
    sim_backend: str = "cpu"  # "gpu" on machines where SAPIEN sees CUDA
    cameras: bool = True  # false: state-only obs mode (expert evaluation speed)
    image_size: int = 128
    render_size: int = 256  # render() frames (the task's human camera) for videos
    max_steps: int | None = None  # default: the limit ManiSkill registers for the task (50 for these)


class ManiSkillEnv(SimEnv):
    """ManiSkill 3 tasks with scripted privileged experts (``plug_vla.sims.maniskill_expert``)."""

    Config: ClassVar[type] = ManiSkillEnvConfig
    embodiment: ClassVar[str] = "maniskill_panda"
    fps: ClassVar[float] = 20.0
    zero_action_fill: ClassVar[dict[int, float]] = {6: 1.0}

    def __init__(self, config: ManiSkillEnvConfig | None = None) -> None:
        config = config or ManiSkillEnvConfig()
        super().__init__(config)
        unknown = [t for t in config.tasks if t not in TASKS]
        if unknown or not config.tasks:
            raise ConfigError(
                f"sim.tasks: {unknown or config.tasks} not supported; choose from {sorted(TASKS)}"
            )
        if config.sim_backend not in ("cpu", "gpu"):
            raise ConfigError(f"sim.sim_backend: must be 'cpu' or 'gpu', got {config.sim_backend!r}")
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401 - registers the tasks

        self._specs = []
        for i, name in enumerate(config.tasks):
            limit = config.max_steps or int(gym.registry[name].max_episode_steps or 50)
            self._specs.append(TaskSpec(i, TASKS[name].instruction, limit, tuple(TASKS[name].subtasks)))
        self._envs: dict[int, Any] = {}
        self._task_index = 0
        self._obs: Any = None
        self._info: dict[str, Any] = {}
        self.seed = 0
        self._t = 0
        self._success = False

    # tasks -------------------------------------------------------------------------------------
    @property
    def suite_name(self) -> str:
        """One suite row in success tables (its tasks below it)."""
        return "maniskill"

    def tasks(self) -> list[TaskSpec]:
        return list(self._specs)

    @property
    def task(self) -> TaskSpec:
        return self._specs[self._task_index]

    @property
    def task_name(self) -> str:
        return self.config.tasks[self._task_index]

    def _make(self, index: int) -> Any:
        if index not in self._envs:
            import gymnasium as gym

            c = self.config
            logging.getLogger("mani_skill").setLevel(
                logging.ERROR
            )  # "CUDA device was not found" on CPU hosts
            self._envs[index] = gym.make(
                c.tasks[index],
                obs_mode="rgb" if c.cameras else "state_dict",
                control_mode=CONTROL_MODE,
                sim_backend=c.sim_backend,
                render_mode="rgb_array",
                sensor_configs={"width": c.image_size, "height": c.image_size},
                human_render_camera_configs={"width": c.render_size, "height": c.render_size},
                max_episode_steps=10_000,  # our own step cap (TaskSpec.max_steps) ends episodes
            )
        return self._envs[index]

    # privileged access (experts; never in observations) -----------------------------------------
    @property
    def maniskill_env(self) -> Any:
        """The ManiSkill ``BaseEnv`` of the current task (cube / goal actors, the agent)."""
        return self._make(self._task_index).unwrapped

    @property
    def info(self) -> dict[str, Any]:
        """The last ``evaluate()`` flags as plain bools."""
        return self._info

    # episode -----------------------------------------------------------------------------------
    def reset(self, seed: int, task: int | None = None, init_state: Any = None) -> dict[str, np.ndarray]:
        """Scene layout from ``seed``; ``init_state`` (a ManiSkill state dict/vector) overrides it."""
        self.seed = int(seed)
        self._task_index = self.seed % len(self._specs) if task is None else int(task)
        if not 0 <= self._task_index < len(self._specs):
            raise ValueError(f"task {self._task_index} out of range (0..{len(self._specs) - 1})")
        env = self._make(self._task_index)
        obs, info = env.reset(seed=self.seed)
        if init_state is not None:
            base = env.unwrapped
            if isinstance(init_state, dict):
                base.set_state_dict(init_state)
            else:
                base.set_state(_torch(np.asarray(init_state, dtype=np.float32)[None]))
            obs, info = base.get_obs(), base.get_info()
        self._obs, self._info = obs, _flags(info)
        self._t, self._success = 0, False
        return self._observe()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], StepInfo]:
        """One normalized ``pd_ee_delta_pose`` action; the filter clips to [-1, 1], drops non-finite ones."""
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape[0] != ACTION_DIM:
            raise ValueError(
                f"ManiSkill actions are {ACTION_DIM}-D [dpos 3, drot 3, gripper], got shape {a.shape}"
            )
        if not np.isfinite(a).all():
            safe, intervened = np.zeros(ACTION_DIM, dtype=np.float32), True
            safe[6] = 1.0 if self._last_gripper() > 0 else -1.0
        else:
            safe = np.clip(a, -1.0, 1.0)
            intervened = bool(np.any(safe != a))
        env = self._make(self._task_index)
        self._obs, _, _, _, info = env.step(_torch(safe[None]))
        self._info = _flags(info)
        self._t += 1
        self._success = self._success or self._info.get("success", False)
        timeout = self._t >= self.task.max_steps
        spec = TASKS[self.task_name]
        progress = {name: self._info.get(key, False) for name, key in spec.subtasks.items()}
        return self._observe(), StepInfo(
            success=self._success,
            done=self._success or timeout,
            subtask_progress=progress,
            extra={"intervention": intervened, "step": self._t, "timeout": timeout and not self._success},
        )

    def _last_gripper(self) -> float:
        """The finger opening as a gripper command sign (for holding it on a dropped action)."""
        q = self.maniskill_env.agent.robot.get_qpos()
        return 1.0 if float(q[0, -1]) > 0.02 else -1.0

    # observations ------------------------------------------------------------------------------
    def state(self) -> np.ndarray:
        u = self.maniskill_env
        qpos = _np(u.agent.robot.get_qpos())[0]
        tcp = u.agent.tcp.pose
        return np.concatenate([qpos, _np(tcp.p)[0], _np(tcp.q)[0]]).astype(np.float32)

    def goal(self) -> np.ndarray:
        name = TASKS[self.task_name].goal
        if name is None:
            return np.zeros(GOAL_DIM, dtype=np.float32)
        return _np(getattr(self.maniskill_env, name).pose.p)[0].astype(np.float32)

    def _observe(self) -> dict[str, np.ndarray]:
        obs = {STATE_KEY: self.state(), GOAL_KEY: self.goal()}
        if self.config.cameras:
            sensors = self._obs["sensor_data"]
            cam = sensors["base_camera"] if "base_camera" in sensors else next(iter(sensors.values()))
            obs[IMAGE_KEY] = np.ascontiguousarray(_np(cam["rgb"])[0])
        return obs

    def render(self) -> np.ndarray:
        return np.ascontiguousarray(_np(self._make(self._task_index).render())[0][..., :3])

    def expert(self) -> Any:
        from plug_vla.sims.maniskill_expert import make_expert

        return make_expert(self.task_name)

    def lerobot_features(self) -> dict[str, dict[str, Any]]:
        s = self.config.image_size
        return {
            IMAGE_KEY: {"dtype": "video", "shape": (s, s, 3), "names": ["height", "width", "channels"]},
            STATE_KEY: {"dtype": "float32", "shape": (STATE_DIM,), "names": list(STATE_NAMES)},
            GOAL_KEY: {"dtype": "float32", "shape": (GOAL_DIM,), "names": list(GOAL_NAMES)},
            "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": list(ACTION_NAMES)},
        }

    def close(self) -> None:
        for env in self._envs.values():
            with contextlib.suppress(Exception):
                env.close()
        self._envs.clear()


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def _torch(x: np.ndarray) -> Any:
    import torch

    return torch.as_tensor(x)


def _flags(info: dict[str, Any]) -> dict[str, bool]:
    """ManiSkill's batched info (tensors of one element) -> plain bools; counters are dropped."""
    out = {}
    for k, v in info.items():
        arr = _np(v)
        if arr.dtype == bool and arr.size == 1:
            out[k] = bool(arr.reshape(-1)[0])
    return out
