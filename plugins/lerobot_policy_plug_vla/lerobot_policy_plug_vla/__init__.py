"""plug_vla policies in lerobot's tools: importing this registers ``--policy.type=plug_vla`` and the
``plug_vla_safety`` processor step (lerobot imports it through its third-party plugin discovery)."""

from lerobot_policy_plug_vla.configuration_plug_vla import PlugVLAConfig
from lerobot_policy_plug_vla.processor_plug_vla import SafetyProcessorStep

__all__ = ["PlugVLAConfig", "SafetyProcessorStep"]
