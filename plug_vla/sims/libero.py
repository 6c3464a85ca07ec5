"""The LIBERO benchmark (``libero`` 0.1.1 on robosuite 1.4) behind the ``SimEnv`` contract.

Runs the protocol the anchors report numbers with: ``OffScreenRenderEnv`` with 256 px cameras,
``env.seed(7)``, episode ``e`` of task ``i`` starting from the suite's official ``init_states[e]``
(``set_init_state`` after ``reset``), ten no-op steps ``[0]*6 + [-1]`` so objects settle, a
per-suite step cap, and success = the env's ``done`` (its BDDL goal holds).

Observations use ``libero_franka``'s dataset keys: ``observation.images.image`` (agentview) and
``observation.images.wrist_image`` exactly as LIBERO renders them (upside down; the embodiment
rotates simulator frames by 180 degrees, and ``dataset_frame`` stores them upright like the public
LeRobot LIBERO datasets), and the 8-D ``observation.state`` = eef position (3) + eef axis-angle (3)
+ gripper finger qpos (2), built as openpi's LIBERO client builds it.

The no-op settle steps run inside ``reset``, so actors see the settled scene and ``TaskSpec.max_steps``
is the suite's policy-step cap (220 / 280 / 300 / 520 / 400). ``reset(seed, task, init_state)``
takes an official episode index (or a flattened MuJoCo state) as ``init_state``; without one, the
episode index is ``seed % 50``, so recorders that only pass seeds still start from official states.

``protocol`` (:data:`PROTOCOLS`) names how an evaluation client feeds the policy, because the anchors'
clients differ and a checkpoint is only comparable under its own: ``plug_vla`` hands the policy the
renders and the state as they are; ``starvla`` is StarVLA's LIBERO client (``examples/LIBERO/eval_files``,
starVLA 3422b9f): 256 px renders rotated 180 degrees and resized to 224 with PIL bilinear (in that
order), no state, one request per chunk with the whole chunk executed open loop, ``env.seed(7)`` once
per task env with LIBERO's default hard reset, as its client builds the env (the seed changes the
renders, not the state, after ``set_init_state``: episode i sees the RNG after i resets, so episodes
match StarVLA's when a task's episodes run in order in one process, ``workers=0``). The gripper
post-processing belongs to the data's convention (``libero_franka``'s ``gripper_convention``: StarVLA's
``1 - 2 * (g > 0.5)`` for its 1 open / 0 close data), applied by evaluation through the embodiment.
A policy directory carries the protocol in its recipe's ``sim`` section (``sim: {name: libero,
protocol: starvla}``), which ``plug-vla eval <dir> sim=libero`` merges under the command line's keys.

One env runs one suite. ``plug-vla eval`` takes several (``sim.suite=[libero_goal,libero_spatial]``,
or ``libero_all`` for the four of :data:`SUITE_GROUPS`) through :func:`expand_suites`, one env and
one results folder per suite, and runs :data:`PROTOCOL_EPISODES` episodes per task unless told
otherwise (``episodes=``, the recipe's ``eval.episodes``).
"""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np

from plug_vla.core.config import ConfigError
from plug_vla.sims.base import SimEnv, StepInfo, TaskSpec

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the mujoco import

SUITE_MAX_STEPS: dict[str, int] = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
# suite groups `plug-vla eval` expands (sim.suite=libero_all): the four suites LIBERO papers average
# (libero_90 is a pre-training suite, reported apart)
SUITE_GROUPS: dict[str, tuple[str, ...]] = {
    "libero_all": ("libero_spatial", "libero_object", "libero_goal", "libero_10"),
}
# episodes per task of the anchors' protocol (50 official init states per task)
PROTOCOL_EPISODES = 50
NOOP: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)
IMAGE_KEY = "observation.images.image"
WRIST_KEY = "observation.images.wrist_image"
STATE_KEY = "observation.state"
STATE_NAMES: list[str] = [
    "eef_x",
    "eef_y",
    "eef_z",
    "eef_ax",
    "eef_ay",
    "eef_az",
    "gripper_qpos_l",
    "gripper_qpos_r",
]
ACTION_NAMES: list[str] = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]


@dataclass(frozen=True)
class ClientProtocol:
    """What an evaluation client sends a policy and how it executes the answer."""

    name: str
    render_size: int | None  # camera renders (None: LiberoEnvConfig.image_size)
    policy_image_size: int | None  # both cameras resized to this with PIL bilinear (None: as rendered)
    send_state: bool  # observation.state in the observations the policy gets
    open_loop_chunks: bool  # one request per chunk, every action of it executed
    # env.seed once when a task's env is built (StarVLA's client), not before every reset: the seed
    # changes the renders (not the state) after set_init_state, so episode i sees the RNG after i resets
    seed_once: bool = False
    hard_reset: bool | None = None  # robosuite's reset mode (None: LiberoEnvConfig.hard_reset)


PROTOCOLS: dict[str, ClientProtocol] = {
    "plug_vla": ClientProtocol("plug_vla", None, None, True, False),
    # StarVLA's LIBERO client: LIBERO_ENV_RESOLUTION 256, ModelClient image_size (224, 224) with
    # Image.BILINEAR after the 180-degree rotation, example = {image, lang} only, step % chunk == 0
    # (OffScreenRenderEnv built with LIBERO's defaults: hard_reset=True); env.seed(7) once per task env
    "starvla": ClientProtocol("starvla", 256, 224, False, True, seed_once=True, hard_reset=True),
}
ProtocolName = Literal["plug_vla", "starvla"]


def pil_resize(img: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (size, size, 3) with PIL's bilinear filter, as StarVLA's client resizes."""
    from PIL import Image

    if img.shape[0] == size and img.shape[1] == size:
        return img
    return np.asarray(Image.fromarray(np.ascontiguousarray(img)).resize((size, size), Image.BILINEAR))


def expand_suites(value: str | Sequence[str]) -> list[str]:
    """``sim.suite`` as a list of suites: one name, a list (``[libero_goal,libero_spatial]``), a
    comma-separated string, or a group (``libero_all``: :data:`SUITE_GROUPS`); duplicates dropped."""
    names = value.split(",") if isinstance(value, str) else [str(v) for v in value]
    out: list[str] = []
    for name in (n.strip() for n in names):
        for suite in SUITE_GROUPS.get(name, (name,)):
            if suite not in SUITE_MAX_STEPS:
                known = sorted(SUITE_MAX_STEPS) + sorted(SUITE_GROUPS)
                raise ConfigError(f"sim.suite: {name!r} is not a LIBERO suite or group ({', '.join(known)})")
            if suite not in out:
                out.append(suite)
    if not out:
        raise ConfigError("sim.suite: no suite given")
    return out


def ensure_libero_config() -> Path:
    """Point LIBERO at a config file before its first import, so it never asks on stdin.

    A user's own ``LIBERO_CONFIG_PATH`` wins when it holds a ``config.yaml``; otherwise ours
    (written by ``plug_vla.sims.libero_setup``, which this runs if needed) is used.
    """
    from plug_vla.sims.libero_setup import libero_config_dir, setup_libero

    own = os.environ.get("LIBERO_CONFIG_PATH")
    if own and (Path(own) / "config.yaml").is_file():
        return Path(own)
    cfg = libero_config_dir()
    if not _config_matches_install(cfg / "config.yaml"):
        msg = setup_libero()
        if not _config_matches_install(cfg / "config.yaml"):
            raise RuntimeError(f"cannot configure LIBERO: {msg}")
    os.environ["LIBERO_CONFIG_PATH"] = str(cfg)
    return cfg


def _config_matches_install(path: Path) -> bool:
    """Our config exists and points at the installed libero package (another checkout or venv
    sharing PLUG_VLA_HOME may have written one for its own, possibly deleted, install)."""
    import importlib.util

    import yaml

    if not path.is_file():
        return False
    try:
        cfg = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError:
        return False
    spec = importlib.util.find_spec("libero")
    if spec is None or not spec.submodule_search_locations:
        return True  # nothing to compare with; the import below reports the missing package
    root = Path(next(iter(spec.submodule_search_locations))) / "libero"
    return str(cfg.get("benchmark_root", "")) == str(root) and Path(str(cfg.get("bddl_files", ""))).is_dir()


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """robosuite (x, y, z, w) quaternion -> axis-angle (3), as openpi's LIBERO client computes it."""
    q = np.asarray(quat, dtype=np.float64)
    w = float(np.clip(q[3], -1.0, 1.0))
    den = np.sqrt(1.0 - w * w)
    if np.isclose(den, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * np.arccos(w) / den


@dataclass
class LiberoEnvConfig:
    """Suite, tasks and rendering. ``cameras: false`` skips all rendering (expert evaluation speed)."""

    suite: str = "libero_goal"  # libero_spatial | libero_object | libero_goal | libero_10 | libero_90
    task_ids: list[int] | None = None  # subset of the suite's task ids (None: all of them)
    image_size: int = 256  # both cameras' renders, square (the anchors' protocol)
    protocol: ProtocolName = "plug_vla"  # how the policy is fed (module docstring, PROTOCOLS)
    cameras: bool = True
    render_size: int | None = None  # render() frames for videos; default image_size
    max_steps: int | None = None  # policy steps per episode; default the suite's cap
    wait_steps: int = 10  # no-op steps inside reset while objects settle
    env_seed: int = 7  # env.seed(...) before every reset (the protocol's seed)
    # robosuite's hard reset reloads the model from XML (4-10 s here). The soft reset plus a cleared
    # gripper command gives bit-identical states (checked on libero_goal after 40 random actions).
    hard_reset: bool = False
    task_order_index: int = 0  # LIBERO's task order of the 10-task suites (0 = the standard one)
    # dataset keys of the two cameras (libero_franka's image_key / wrist_key; HuggingFaceVLA/libero
    # calls the wrist camera observation.images.image2)
    image_key: str = IMAGE_KEY
    wrist_key: str = WRIST_KEY


class LiberoEnv(SimEnv):
    """A LIBERO suite; one robosuite env per task, built again when the task changes (3-16 s)."""

    Config: ClassVar[type] = LiberoEnvConfig
    embodiment: ClassVar[str] = "libero_franka"
    # One dataset frame per control step, labelled 10 fps like the LeRobot LIBERO datasets
    # (and libero_franka); the robosuite controller itself runs at 20 Hz.
    fps: ClassVar[float] = 10.0
    # The zero-action baseline sends LIBERO's no-op: zero motion, gripper open.
    zero_action_fill: ClassVar[dict[int, float]] = {6: -1.0}
    episodes_per_task: ClassVar[bool] = True  # evaluation runs N official episodes of every task
    default_episodes: ClassVar[int] = PROTOCOL_EPISODES  # plug-vla eval's N without episodes= or a recipe's
    # plug-vla eval runs one env per suite of sim.suite=[...] / libero_all (evaluate.sim_suites)
    expand_suites = staticmethod(expand_suites)

    def __init__(self, config: LiberoEnvConfig | None = None) -> None:
        config = config or LiberoEnvConfig()
        super().__init__(config)
        if config.suite in SUITE_GROUPS or "," in config.suite:
            raise ConfigError(
                f"sim.suite: {config.suite!r} names several suites; one LiberoEnv runs one suite "
                "(plug-vla eval runs each of them in turn)"
            )
        if config.suite not in SUITE_MAX_STEPS:
            raise ConfigError(f"sim.suite: {config.suite!r} is not one of {sorted(SUITE_MAX_STEPS)}")
        if config.protocol not in PROTOCOLS:
            raise ConfigError(f"sim.protocol: {config.protocol!r} is not one of {sorted(PROTOCOLS)}")
        self.protocol = PROTOCOLS[config.protocol]
        if self.protocol.render_size is not None and config.image_size != self.protocol.render_size:
            raise ConfigError(
                f"sim.image_size={config.image_size}: protocol {config.protocol} renders at "
                f"{self.protocol.render_size} px (drop image_size, or use protocol=plug_vla)"
            )
        ensure_libero_config()
        from libero.libero import benchmark

        with contextlib.redirect_stdout(io.StringIO()):  # "[info] using task orders ..."
            self.benchmark = benchmark.get_benchmark_dict()[config.suite](config.task_order_index)
        n = self.benchmark.get_num_tasks()
        ids = list(range(n)) if config.task_ids is None else [int(i) for i in config.task_ids]
        bad = [i for i in ids if not 0 <= i < n]
        if bad or not ids:
            raise ConfigError(f"sim.task_ids: {config.task_ids} outside 0..{n - 1} of {config.suite}")
        cap = config.max_steps or SUITE_MAX_STEPS[config.suite]
        self._specs: dict[int, TaskSpec] = {}
        self._goals: dict[int, list[list[str]]] = {}
        for i in ids:
            goal = self._goal_of(i)
            self._goals[i] = goal
            self._specs[i] = TaskSpec(
                i, self.benchmark.get_task(i).language, cap, tuple(predicate_name(g) for g in goal)
            )
        self._init_states: dict[int, np.ndarray] = {}
        self._env: Any = None
        self._env_task: int | None = None
        self._task_index = ids[0]
        self._raw: dict[str, Any] = {}
        self.seed = 0
        self.episode = 0
        self._t = 0
        self._success = False

    # tasks -------------------------------------------------------------------------------------
    @property
    def open_loop_chunks(self) -> bool:
        """The protocol executes each predicted chunk whole (evaluation replans only when it runs out)."""
        return self.protocol.open_loop_chunks

    @property
    def suite_name(self) -> str:
        return self.config.suite

    def tasks(self) -> list[TaskSpec]:
        return list(self._specs.values())

    @property
    def task(self) -> TaskSpec:
        return self._specs[self._task_index]

    def _goal_of(self, task: int) -> list[list[str]]:
        """The task's BDDL goal predicates (each one a subtask), read without building the env."""
        from libero.libero import get_libero_path
        from libero.libero.envs.bddl_utils import robosuite_parse_problem

        t = self.benchmark.get_task(task)
        bddl = Path(get_libero_path("bddl_files")) / t.problem_folder / t.bddl_file
        return [list(map(str, g)) for g in robosuite_parse_problem(str(bddl))["goal_state"]]

    def init_states(self, task: int | None = None) -> np.ndarray:
        """The official initial states of a task, (n_episodes, state_dim)."""
        i = self._task_index if task is None else int(task)
        if i not in self._init_states:
            self._init_states[i] = np.asarray(self.benchmark.get_task_init_states(i))
        return self._init_states[i]

    # privileged access (experts, success detail; never in observations) ----------------------
    @property
    def robosuite_env(self) -> Any:
        """The underlying LIBERO / robosuite env (``OffScreenRenderEnv.env``)."""
        return self._env.env

    @property
    def raw_obs(self) -> dict[str, Any]:
        """The last robosuite observation dict (object poses included)."""
        return self._raw

    @property
    def goal(self) -> list[list[str]]:
        return self._goals[self._task_index]

    # episode -----------------------------------------------------------------------------------
    def _ensure_env(self, task: int) -> None:
        if self._env is not None and self._env_task == task:
            return
        self._close_env()
        from libero.libero import get_libero_path
        from libero.libero.envs import OffScreenRenderEnv

        t = self.benchmark.get_task(task)
        c = self.config
        self._env = OffScreenRenderEnv(
            bddl_file_name=str(Path(get_libero_path("bddl_files")) / t.problem_folder / t.bddl_file),
            camera_heights=c.image_size,
            camera_widths=c.image_size,
            use_camera_obs=c.cameras,
            hard_reset=c.hard_reset if self.protocol.hard_reset is None else self.protocol.hard_reset,
        )
        self._env_task = task
        if self.protocol.seed_once:
            self._env.seed(c.env_seed)

    def reset(self, seed: int, task: int | None = None, init_state: Any = None) -> dict[str, np.ndarray]:
        """Official episode ``init_state`` (index) or ``seed % n`` of ``task``, settled by the wait steps."""
        self.seed = int(seed)
        if task is None:
            ids = list(self._specs)
            task = ids[self.seed % len(ids)]
        task = int(task)
        if task not in self._specs:
            raise ValueError(f"task {task} is not among this env's tasks {list(self._specs)}")
        self._task_index = task
        self._ensure_env(task)
        states = self.init_states(task)
        if init_state is None or isinstance(init_state, int | np.integer):
            self.episode = int(self.seed if init_state is None else init_state) % len(states)
            state = states[self.episode]
        else:
            self.episode = -1
            state = np.asarray(init_state, dtype=np.float64)
        if not self.protocol.seed_once:
            self._env.seed(self.config.env_seed)
        self._env.reset()
        for robot in self.robosuite_env.robots:  # the gripper's command ramp outlives a soft reset
            robot.gripper.current_action = np.zeros(robot.gripper.dof)
        self._raw = self._env.set_init_state(state)
        for _ in range(self.config.wait_steps):
            self._raw, _, _, _ = self._env.step(list(NOOP))
        self._t = 0
        self._success = False
        return self._observe()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], StepInfo]:
        """One 7-D OSC delta-pose action in [-1, 1]; out-of-range or non-finite actions are filtered.

        The filter (clip to [-1, 1]; the no-op for any non-finite action) is reported as an
        intervention in ``StepInfo.extra``.
        """
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != 7:
            raise ValueError(f"LIBERO actions are 7-D [dpos 3, drot 3, gripper], got shape {a.shape}")
        if not np.isfinite(a).all():
            safe, intervened = np.array(NOOP), True
        else:
            safe = np.clip(a, -1.0, 1.0)
            intervened = bool(np.any(safe != a))
        self._raw, _, done, _ = self._env.step(safe.tolist())
        self._t += 1
        self._success = self._success or bool(done)
        progress = self.goal_progress()
        timeout = self._t >= self.task.max_steps
        info = StepInfo(
            success=self._success,
            done=self._success or timeout,
            subtask_progress=progress,
            extra={
                "intervention": intervened,
                "step": self._t,
                "timeout": timeout and not self._success,
                "episode": self.episode,
            },
        )
        return self._observe(), info

    def goal_progress(self) -> dict[str, bool]:
        """Each BDDL goal predicate of the task, evaluated on the current state."""
        env = self.robosuite_env
        return {predicate_name(g): bool(env._eval_predicate(g)) for g in self.goal}

    # observations ------------------------------------------------------------------------------
    def state(self) -> np.ndarray:
        r = self._raw
        return np.concatenate(
            [r["robot0_eef_pos"], quat2axisangle(r["robot0_eef_quat"]), r["robot0_gripper_qpos"]]
        ).astype(np.float32)

    def _observe(self) -> dict[str, np.ndarray]:
        p = self.protocol
        obs = {STATE_KEY: self.state()} if p.send_state else {}
        if self.config.cameras:
            for key, cam in (
                (self.config.image_key, "agentview_image"),
                (self.config.wrist_key, "robot0_eye_in_hand_image"),
            ):
                img = self._raw[cam]
                if p.policy_image_size is not None:
                    # the client resizes the ROTATED render; frames stay in the render's orientation here
                    # (the embodiment rotates simulator frames), so rotate, resize, rotate back
                    img = pil_resize(img[::-1, ::-1], p.policy_image_size)[::-1, ::-1]
                obs[key] = np.ascontiguousarray(img)
        return obs

    def dataset_frame(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Upright frames for datasets (the public LeRobot LIBERO layout, ``dataset_upright: true``)."""
        out = dict(obs)
        for k in (self.config.image_key, self.config.wrist_key):
            if k in out:
                out[k] = np.ascontiguousarray(out[k][::-1, ::-1])
        return out

    def render(self) -> np.ndarray:
        """Upright agentview frame for videos (the camera observation when sizes match)."""
        size = self.config.render_size or self.config.image_size
        if self.config.cameras and size == self.config.image_size:
            img = self._raw["agentview_image"]
        else:
            img = self._env.sim.render(camera_name="agentview", width=size, height=size)
        return np.ascontiguousarray(img[::-1, ::-1])

    def expert(self) -> Any:
        from plug_vla.sims.libero_expert import LiberoPickPlaceExpert

        return LiberoPickPlaceExpert()

    def lerobot_features(self) -> dict[str, dict[str, Any]]:
        s = self.config.image_size
        img = {"dtype": "video", "shape": (s, s, 3), "names": ["height", "width", "channels"]}
        return {
            self.config.image_key: dict(img),
            self.config.wrist_key: dict(img),
            STATE_KEY: {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)},
            "action": {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
        }

    def _close_env(self) -> None:
        if self._env is not None:
            with contextlib.suppress(Exception):
                self._env.close()
        self._env, self._env_task = None, None

    def close(self) -> None:
        self._close_env()


def predicate_name(goal: list[str]) -> str:
    """``['on', 'bowl_1', 'plate_1']`` -> ``'on(bowl_1, plate_1)'`` (a subtask key in records)."""
    return f"{goal[0]}({', '.join(goal[1:])})"
