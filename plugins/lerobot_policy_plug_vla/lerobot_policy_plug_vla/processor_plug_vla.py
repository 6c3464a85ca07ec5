"""The plug_vla policy's lerobot processors: ``plug_vla_safety``, plug_vla's ``SafetyFilter`` as the
last postprocessor step, so every action lerobot sends to the robot (and records) has been filtered.

lerobot resolves ``make_plug_vla_pre_post_processors`` by naming convention (``processor_<type>``
beside ``configuration_<type>``). The preprocessor is empty: the policy's embodiment does its own
normalization from the policy directory's stats, so lerobot's normalizer must not run as well.

Each intervention is logged (python logging, through the filter) and, with ``safety_log``, written
as one JSON line: ``{"event": "intervention", "episode", "step", "kind", "dims", "detail", "raw",
"sent"}``. ``reset`` (lerobot's inference engine calls it at every episode start) writes an
``episode_start`` line once the previous episode has run, and forgets the last command: a new
episode starts from wherever the robot was reset to, so the velocity limit of its first command
has no previous command to measure against (the command limits and the workspace box still hold).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    PolicyAction,
    PolicyActionProcessorStep,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from lerobot_policy_plug_vla.configuration_plug_vla import PlugVLAConfig

log = logging.getLogger(__name__)


def _json_floats(x: np.ndarray) -> list[float | None]:
    return [None if not math.isfinite(float(v)) else float(v) for v in np.asarray(x).reshape(-1)]


@ProcessorStepRegistry.register("plug_vla_safety")
@dataclass
class SafetyProcessorStep(PolicyActionProcessorStep):
    """``spec``: SafetyConfig fields (plus ``fk``) as ``plug-vla serve --safety`` reads them; ``dim``:
    the policy's raw action width; ``log_path``: JSONL of interventions; ``policy_dir``: named in it."""

    spec: dict[str, Any] | None = None
    dim: int = 0
    log_path: str | None = None
    policy_dir: str | None = None

    def __post_init__(self) -> None:
        from plug_vla.serve.safety_hook import safety_factory

        self.filter = safety_factory(dict(self.spec or {}), int(self.dim))().filter
        self.episode, self.step, self._started = 0, 0, False
        self._log = None
        if self.log_path:
            p = Path(self.log_path)
            p.parent.mkdir(parents=True, exist_ok=True)
            self._log = open(p, "a", buffering=1)  # noqa: SIM115 - one line per event, kept open
            self._write({"event": "session", "policy_dir": self.policy_dir, "safety": self.spec or {}})

    def _write(self, rec: dict[str, Any]) -> None:
        if self._log is not None:
            self._log.write(json.dumps({"time": time.time(), **rec}) + "\n")

    def action(self, action: PolicyAction) -> PolicyAction:
        from plug_vla.serve.safety import SafetyError

        a = action.detach().cpu().double().reshape(-1).numpy()
        try:
            res = self.filter.filter(a)
        except SafetyError as e:
            self._write({"event": "stop", "episode": self.episode, "step": self.step, "detail": str(e)})
            raise SafetyError(f"{e}; nothing was sent to the robot") from None
        for note in res.interventions:
            self._write(
                {
                    "event": "intervention",
                    "episode": self.episode,
                    "step": self.step,
                    "kind": note.kind,
                    "dims": list(note.dims),
                    "detail": note.detail,
                    "raw": _json_floats(a),
                    "sent": _json_floats(res.action) if res.action is not None else None,
                }
            )
        if res.action is None:  # a stop decision (stale command with on_stale=stop)
            raise SafetyError("the safety filter stopped the robot; nothing was sent")
        self.step += 1
        out = torch.as_tensor(res.action, dtype=action.dtype).reshape(action.shape)
        return out.to(action.device)

    def reset(self) -> None:
        if self.step:  # lerobot also resets once before the first episode: only a run episode counts
            self.episode += 1
        if self.step or not self._started:
            self._write({"event": "episode_start", "episode": self.episode})
            self._started = True
        self.step = 0
        self.filter.last = None

    def get_config(self) -> dict[str, Any]:
        return {"spec": self.spec, "dim": self.dim, "log_path": self.log_path, "policy_dir": self.policy_dir}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def safety_spec(config: PlugVLAConfig) -> dict[str, Any]:
    """``--policy.safety`` if given, else ``<policy_dir>/safety.yaml`` if present, else ``default``."""
    from plug_vla.serve.safety_hook import read_safety_spec

    spec = config.safety
    if spec is None and config.policy_dir:
        for name in ("safety.yaml", "safety.yml", "safety.json"):
            if (Path(config.policy_dir) / name).exists():
                spec = str(Path(config.policy_dir) / name)
                break
    return read_safety_spec(spec or "default")


def raw_action_dim(policy_dir: str) -> int:
    """The policy's raw action width from its ``schema.json`` (what the embodiment decodes to)."""
    schema = json.loads((Path(policy_dir) / "schema.json").read_text())
    return int(sum(int(k["dim"]) for k in schema["action"]))


def make_plug_vla_pre_post_processors(
    config: PlugVLAConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> tuple[PolicyProcessorPipeline, PolicyProcessorPipeline]:
    """An empty preprocessor (the embodiment normalizes) and the safety step as the postprocessor."""
    if not config.policy_dir:
        raise ValueError("--policy.policy_dir: which plug_vla policy directory?")
    dim = raw_action_dim(config.policy_dir)
    step = SafetyProcessorStep(
        spec=safety_spec(config), dim=dim, log_path=config.safety_log, policy_dir=config.policy_dir
    )
    pre = PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](
        steps=[], name=POLICY_PREPROCESSOR_DEFAULT_NAME
    )
    post = PolicyProcessorPipeline[PolicyAction, PolicyAction](
        steps=[step],
        name=POLICY_POSTPROCESSOR_DEFAULT_NAME,
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    return pre, post
