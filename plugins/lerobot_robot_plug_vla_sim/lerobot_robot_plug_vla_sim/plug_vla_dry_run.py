"""``--robot.type=plug_vla_dry_run``: any lerobot robot observed but never commanded.

The wrapped driver connects and reads its sensors as usual (a real arm holds its pose under its
own controller); ``send_action`` writes the command to ``<log_dir>/commands.jsonl`` and to the log
and returns it, never calling the driver's ``send_action``: nothing reaches the motors, and the
recorded dataset shows what would have been sent.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from lerobot.robots.robot import Robot

from lerobot_robot_plug_vla_sim.config_plug_vla_sim import PlugVLADryRunConfig, inner_config
from lerobot_robot_plug_vla_sim.plug_vla_sim import _jsonl

log = logging.getLogger(__name__)


class PlugVLADryRun(Robot):
    config_class = PlugVLADryRunConfig
    name = "plug_vla_dry_run"

    def __init__(self, config: PlugVLADryRunConfig) -> None:
        from lerobot.robots import make_robot_from_config

        super().__init__(config)
        self.config = config
        self.inner = make_robot_from_config(inner_config(config.inner))
        self.log_path = Path(config.log_dir) / "commands.jsonl" if config.log_dir else None
        self.sent = 0

    @property
    def observation_features(self) -> dict[str, Any]:
        return self.inner.observation_features

    @property
    def action_features(self) -> dict[str, Any]:
        return self.inner.action_features

    @property
    def cameras(self) -> dict[str, Any]:
        return getattr(self.inner, "cameras", {})

    @property
    def is_connected(self) -> bool:
        return self.inner.is_connected

    @property
    def is_calibrated(self) -> bool:
        return self.inner.is_calibrated

    def calibrate(self) -> None:
        self.inner.calibrate()

    def configure(self) -> None:
        self.inner.configure()

    def connect(self, calibrate: bool = True) -> None:
        self.inner.connect(calibrate=calibrate)

    def get_observation(self) -> dict[str, Any]:
        return self.inner.get_observation()

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        rec = {"time": time.time(), "n": self.sent, "command": {k: float(v) for k, v in action.items()}}
        _jsonl(self.log_path, rec)
        log.info("dry run, not sent to %s: %s", self.inner, rec["command"])
        self.sent += 1
        return action

    def disconnect(self) -> None:
        self.inner.disconnect()
