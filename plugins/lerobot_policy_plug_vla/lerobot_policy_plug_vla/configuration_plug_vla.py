"""``--policy.type=plug_vla``: a plug_vla policy directory as a lerobot policy config.

lerobot 0.6.1 refuses ``--policy.path`` together with ``--policy.type`` ("Cannot specify both"),
and ``--policy.path`` expects lerobot's own files (a ``config.json`` with a ``type`` key and
``policy_pre/postprocessor.json``) that a plug_vla policy directory does not have. So the plug_vla
directory is a field of this config: ``--policy.type=plug_vla --policy.policy_dir=<dir>``; lerobot
then builds the processors from this config (``processor_plug_vla``), not from files.

Chunk execution defaults to what the policy's recipe evaluated with (``eval.chunking``, else
``eval.replan_every``); the ``chunk_*`` fields override it. The safety filter defaults to
``<policy_dir>/safety.yaml`` when present, else a filter that only rejects non-finite commands;
``safety`` overrides it (a YAML/JSON mapping of ``plug_vla.serve.safety.SafetyConfig`` fields, the same
file ``plug-vla serve --safety`` reads, or ``default``).
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.optim import AdamConfig


@PreTrainedConfig.register_subclass("plug_vla")
@dataclass
class PlugVLAConfig(PreTrainedConfig):
    policy_dir: str | None = None  # a plug_vla policy directory (plug-vla train writes <run>/policy)
    # chunk execution (plug_vla.heads.chunking.ChunkExecution); None = the recipe's eval settings
    chunk_mode: str | None = None  # replan | ensemble | rtc
    chunk_execute: int | None = None  # actions run per chunk before predicting again
    chunk_delay: int | None = None
    chunk_ensemble_decay: float | None = None
    # safety filter applied in the postprocessor to every action before it reaches the robot
    safety: str | None = None  # YAML/JSON of SafetyConfig fields | "default"; None = policy_dir/safety.yaml
    safety_log: str | None = None  # JSONL of every intervention (plug-vla report reads it)
    instruction: str | None = None  # overrides lerobot's --task / --dataset.single_task for the policy

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.chunk_mode is not None and self.chunk_mode not in ("replan", "ensemble", "rtc"):
            raise ValueError(f"--policy.chunk_mode={self.chunk_mode!r}: expected replan, ensemble or rtc")

    @property
    def observation_delta_indices(self) -> None:
        return None  # one observation step, as plug_vla's embodiments encode it

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamConfig:
        """plug_vla policies train with ``plug-vla train``; lerobot-train is not their trainer."""
        return AdamConfig(lr=1e-4)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        """Features come from the policy directory's embodiment when the policy loads."""
