"""``--robot.type=plug_vla_sim`` and ``--robot.type=plug_vla_dry_run`` configs."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.robots.config import RobotConfig


@RobotConfig.register_subclass("plug_vla_sim")
@dataclass(kw_only=True)
class PlugVLASimConfig(RobotConfig):
    """A registered plug_vla simulator (``plug-vla list sims``) behind lerobot's Robot interface.

    Episode i of a session is scene ``seed + i`` with task ``task`` (``plug-vla eval`` with
    ``seed=S task=T`` runs the same scenes). lerobot tells every episode one instruction
    (``--dataset.single_task``): give the one of ``task`` (the log records the scene's own).
    """

    sim: str = "mujoco"
    task: int = 0
    seed: int = 1_000_000
    image_size: int | None = None  # the sim's camera size (must match the policy's embodiment)
    max_steps: int | None = None  # the sim's episode cap (control steps); None = the sim's default
    log_dir: str | None = None  # episodes.jsonl (outcomes) and commands.jsonl (dry run) go here
    dry_run: bool = False  # log every command, step nothing (the scene stays as it is)


@RobotConfig.register_subclass("plug_vla_dry_run")
@dataclass(kw_only=True)
class PlugVLADryRunConfig(RobotConfig):
    """Any lerobot robot, observed but never commanded:
    ``--robot.inner='{type: so100_follower, port: /dev/ttyACM0}'`` (YAML of the wrapped robot's
    config; a nested RobotConfig field would make draccus recurse into this choice forever).
    Every command goes to ``<log_dir>/commands.jsonl`` and the log instead of the motors."""

    inner: str = "{type: plug_vla_sim}"
    log_dir: str | None = None


def inner_config(spec: str) -> RobotConfig:
    """``--robot.inner`` YAML -> the wrapped robot's config, decoded by draccus as lerobot would."""
    import draccus
    import yaml

    node = yaml.safe_load(spec) or {}
    if not isinstance(node, dict) or "type" not in node:
        raise ValueError(
            f"--robot.inner={spec!r}: expected a mapping with a 'type', e.g. '{{type: so100_follower}}'"
        )
    return draccus.decode(RobotConfig, node)
