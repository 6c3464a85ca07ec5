"""plug_vla simulators as lerobot robots (``--robot.type=plug_vla_sim``) and a dry-run wrapper for any
lerobot robot (``--robot.type=plug_vla_dry_run --robot.robot.type=...``); lerobot imports this
package through its third-party plugin discovery, which registers both configs."""

from lerobot_robot_plug_vla_sim.config_plug_vla_sim import PlugVLADryRunConfig, PlugVLASimConfig
from lerobot_robot_plug_vla_sim.plug_vla_dry_run import PlugVLADryRun
from lerobot_robot_plug_vla_sim.plug_vla_sim import PlugVLASim

__all__ = ["PlugVLADryRun", "PlugVLADryRunConfig", "PlugVLASim", "PlugVLASimConfig"]
