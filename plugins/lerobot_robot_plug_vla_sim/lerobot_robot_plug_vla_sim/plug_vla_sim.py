"""plug_vla's simulators as a lerobot ``Robot``, so the whole real-robot path (``lerobot-rollout``,
its strategies, its dataset writer, its signal handling) runs here end to end.

Features: every ``observation.state`` dim of the sim is a motor ``<name>.pos`` and every action dim
``<name>.pos`` (lerobot routes only ``.pos`` / ``.vel`` scalars to the policy and the dataset), every
camera ``<name>: (H, W, 3)``. lerobot rebuilds ``observation.state``, ``observation.images.<name>``
and ``action`` from them in the sim's own order, so its frames carry the sim's dataset keys.

Episodes: lerobot runs an episode for ``--dataset.episode_time_s`` wall seconds and then, without
a teleoperator, moves the robot back to its initial position by commanding the observed ``.pos``
keys (``--strategy.reset_to_initial_position``, on by default). A command with keys other than the
action features is that move: for a simulator it means "reset", so the first one lays out the next
scene (seed + 1) and the rest are ignored. When the sim ends an episode itself (success, another
object, its step cap) the scene freezes and further commands are ignored until that reset, so the
sim runs exactly the steps ``plug-vla eval`` would, however long lerobot's episode lasts.
Outcomes (success, subtasks, steps, why it ended) go to ``<log_dir>/episodes.jsonl``.
"""

from __future__ import annotations

import json
import logging
import time
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from lerobot_robot_plug_vla_sim.config_plug_vla_sim import PlugVLASimConfig

log = logging.getLogger(__name__)


def _jsonl(path: Path | None, rec: dict[str, Any]) -> None:
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps(rec, default=float) + "\n")


class PlugVLASim(Robot):
    config_class = PlugVLASimConfig
    name = "plug_vla_sim"

    def __init__(self, config: PlugVLASimConfig) -> None:
        super().__init__(config)
        self.config = config
        self.env: Any = None
        self._obs: dict[str, np.ndarray] = {}
        self.episode = -1
        self.log_dir = Path(config.log_dir) if config.log_dir else None

    # -- features (valid before connect: lerobot reads them to build the dataset) -----------------
    def _sim_node(self) -> dict[str, Any]:
        node: dict[str, Any] = {"name": self.config.sim}
        if self.config.image_size is not None:
            node["image_size"] = self.config.image_size
        if self.config.max_steps is not None:
            node["max_steps"] = self.config.max_steps
        return node

    @cached_property
    def _features(self) -> dict[str, dict[str, Any]]:
        """The sim's LeRobot features, from its config alone (no scene is built)."""
        from plug_vla.core.config import bind
        from plug_vla.core.registry import SIMS

        node = self._sim_node()
        cls = SIMS.get(node.pop("name"))
        probe = cls.__new__(cls)  # lerobot_features() reads only the config
        probe.config = bind(cls.Config, node, where="robot (sim)")
        feats = probe.lerobot_features()
        for key in feats:
            if key not in ("observation.state", "action") and not key.startswith("observation.images."):
                raise ValueError(f"sim {self.config.sim!r}: feature {key!r} has no lerobot robot equivalent")
        return feats

    @property
    def _state_names(self) -> list[str]:
        return list(self._features["observation.state"]["names"])

    @property
    def _action_names(self) -> list[str]:
        return list(self._features["action"]["names"])

    @property
    def _cameras(self) -> dict[str, tuple[int, int, int]]:
        return {
            k.removeprefix("observation.images."): tuple(v["shape"])
            for k, v in self._features.items()
            if k.startswith("observation.images.")
        }

    @property
    def observation_features(self) -> dict[str, Any]:
        return {**{f"{n}.pos": float for n in self._state_names}, **self._cameras}

    @property
    def action_features(self) -> dict[str, Any]:
        return {f"{n}.pos": float for n in self._action_names}

    @property
    def cameras(self) -> dict[str, Any]:
        return dict(self._cameras)

    # -- lifecycle -------------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self.env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def connect(self, calibrate: bool = True) -> None:
        from plug_vla.evaluation.evaluate import make_sim

        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} already connected")
        self.env = make_sim(self._sim_node())
        n = len(self.env.tasks())
        if not 0 <= self.config.task < n:
            raise ValueError(f"--robot.task={self.config.task}: sim {self.config.sim!r} has tasks 0..{n - 1}")
        self._new_scene()
        log.info("%s connected: scene seed %d, task %r", self, self.seed, self.env.instruction)

    def _new_scene(self) -> None:
        self.episode += 1
        self.seed = self.config.seed + self.episode
        self._obs = self.env.reset(seed=self.seed, task=self.config.task)
        self.steps, self.done, self.success, self.info = 0, False, False, None
        self.tts: float | None = None
        self.reached = {name: False for name in self.env.task.subtasks}
        self.first: dict[str, int] = {}
        self.t0 = time.perf_counter()

    def _finish_episode(self) -> None:
        from plug_vla.evaluation.evaluate import end_reason

        if self.steps == 0:
            return
        ended = end_reason(self.success, self.info) if self.done else "cut"
        rec = {
            "episode": self.episode,
            "seed": self.seed,
            "task": self.config.task,
            "instruction": self.env.instruction,
            "sim": self.config.sim,
            "success": bool(self.success),
            "steps": self.steps,
            "fps": float(self.env.fps),
            "time_to_success_s": self.tts,
            "subtasks": self.reached,
            "subtask_steps": self.first,
            "ended": ended,  # "cut": lerobot's episode time ran out before the sim ended it
            "wall_s": time.perf_counter() - self.t0,
            "dry_run": self.config.dry_run,
        }
        _jsonl(self.log_dir / "episodes.jsonl" if self.log_dir else None, rec)
        log.info("episode %d (seed %d): %s after %d steps", self.episode, self.seed, ended, self.steps)

    # -- I/O -------------------------------------------------------------------------------------
    def get_observation(self) -> dict[str, Any]:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        state = np.asarray(self._obs["observation.state"], dtype=np.float32)
        out: dict[str, Any] = {f"{n}.pos": float(state[i]) for i, n in enumerate(self._state_names)}
        for cam in self._cameras:
            out[cam] = np.asarray(self._obs[f"observation.images.{cam}"])
        return out

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        keys = list(self.action_features)
        if set(action) != set(keys):  # lerobot's return-to-initial-position move: reset the scene
            if self.steps:
                self._finish_episode()
                self._new_scene()
            return action
        vec = np.array([float(action[k]) for k in keys], dtype=np.float64)
        if self.config.dry_run:
            _jsonl(
                self.log_dir / "commands.jsonl" if self.log_dir else None,
                {
                    "time": time.time(),
                    "episode": self.episode,
                    "command": dict(zip(keys, vec.tolist(), strict=True)),
                },
            )
            log.info("dry run: not sent %s", dict(zip(keys, vec.round(4).tolist(), strict=True)))
            self.steps += 1
            return action
        if self.done:
            return action  # the sim ended this episode: the scene holds until lerobot resets it
        self._obs, info = self.env.step(vec)
        self.steps += 1
        self.info = info
        for name, ok in info.subtask_progress.items():
            self.reached[name] = self.reached.get(name, False) or bool(ok)
            if ok and name not in self.first:
                self.first[name] = self.steps
        if info.success and self.tts is None:
            self.tts = self.steps / float(self.env.fps)
        self.success = self.success or bool(info.success)
        self.done = bool(info.done)
        return action

    def disconnect(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        self._finish_episode()
        self.env.close()
        self.env = None
