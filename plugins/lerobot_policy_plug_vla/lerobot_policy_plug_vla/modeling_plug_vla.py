"""``PlugVLAPolicy``: a plug_vla ``VLAPolicy`` behind lerobot's ``PreTrainedPolicy`` interface.

lerobot's rollout engine builds one observation frame per control tick from the robot's features
(``observation.state`` from the ``.pos`` motors in robot order, ``observation.images.<camera>``
as float CHW in [0, 1], ``task``) and calls ``select_action``. Those are the dataset keys a plug_vla
embodiment declares for data recorded from the same robot, so the frame goes through the policy's
own ``Embodiment.encode_env`` (normalization, rotations, camera checks) unchanged, and the chunk
comes back through ``Embodiment.decode`` in the dataset's action layout, which is the order of the
robot's action features. A key or width that does not match fails with the key named.

Chunks are executed by ``plug_vla.heads.chunking`` (replan interval, temporal ensembling, RTC),
configured as the policy's recipe evaluated it unless ``--policy.chunk_*`` says otherwise.

Training is ``plug-vla train``'s job: ``forward`` refuses.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from lerobot_policy_plug_vla.configuration_plug_vla import PlugVLAConfig

log = logging.getLogger(__name__)

FAULT_ENV = "PLUG_VLA_FAULT_ACTION"


def chunk_execution(policy: Any, config: PlugVLAConfig) -> Any:
    """The policy recipe's ``eval.chunking`` (or ``eval.replan_every``), with the CLI's fields on top."""
    from plug_vla.heads.chunking import ChunkExecution

    ev = dict((policy.meta.recipe.get("eval") or {}) if policy.meta else {})
    node = dict(ev.get("chunking") or {})
    if not node and ev.get("replan_every"):
        node = {"mode": "replan", "execute": int(ev["replan_every"])}
    for field, key in (
        ("chunk_mode", "mode"),
        ("chunk_execute", "execute"),
        ("chunk_delay", "delay"),
        ("chunk_ensemble_decay", "ensemble_decay"),
    ):
        v = getattr(config, field)
        if v is not None:
            node[key] = v
    return ChunkExecution(**node)


def parse_faults(spec: str | None) -> dict[int, str]:
    """Tests only: ``PLUG_VLA_FAULT_ACTION="nan@5,far@8"`` replaces the action at those steps of each
    episode (0-based) with NaN / a target 10 m away, to prove the safety step end to end."""
    out: dict[int, str] = {}
    for part in (spec or "").split(","):
        if part.strip():
            kind, _, step = part.strip().partition("@")
            if kind not in ("nan", "far") or not step.isdigit():
                raise ValueError(f"{FAULT_ENV}: {part!r} is not nan@<step> or far@<step>")
            out[int(step)] = kind
    return out


class PlugVLAPolicy(PreTrainedPolicy):
    config_class = PlugVLAConfig
    name = "plug_vla"

    def __init__(self, config: PlugVLAConfig, **kwargs: Any) -> None:
        super().__init__(config)
        from lerobot.configs import FeatureType, PolicyFeature

        from plug_vla.compose.policy import VLAPolicy

        if not config.policy_dir:
            raise ValueError(
                "--policy.policy_dir: which plug_vla policy directory? (plug-vla train writes <run>/policy)"
            )
        self.vla = VLAPolicy.from_dir(config.policy_dir)
        emb = self.vla.embodiment
        feats: dict[str, PolicyFeature] = {}
        for c in emb.cameras():
            feats[c.key] = PolicyFeature(FeatureType.VISUAL, tuple(c.shape))
        for k in emb.state_keys():
            feats[k.key] = PolicyFeature(FeatureType.STATE, (k.dim,))
        config.input_features = feats
        config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (emb.raw_action_dim,))}
        self.execution = chunk_execution(self.vla, config)
        self.horizon = int(self.vla.head.horizon)
        self._faults = parse_faults(os.environ.get(FAULT_ENV))
        self._raw: dict[str, np.ndarray] = {}
        self._instruction = ""
        self.executor = self.execution.executor(self._predict, self.horizon)
        log.info("plug_vla %s: %s", config.policy_dir, self.execution.describe(self.horizon))

    @classmethod
    def from_pretrained(  # type: ignore[override]
        cls,
        pretrained_name_or_path: str | Path | None = None,
        *,
        config: PlugVLAConfig | None = None,
        **_: Any,
    ) -> PlugVLAPolicy:
        """lerobot calls this with ``config.pretrained_path`` (None with ``--policy.type``)."""
        config = config or PlugVLAConfig()
        if pretrained_name_or_path and not config.policy_dir:
            config.policy_dir = str(pretrained_name_or_path)
        policy = cls(config)
        policy.eval()
        return policy

    # -- lerobot frame <-> plug_vla raw observation ------------------------------------------------
    def _raw_obs(self, batch: dict[str, Any]) -> dict[str, np.ndarray]:
        emb = self.vla.embodiment
        raw: dict[str, np.ndarray] = {}
        for key in [c.key for c in emb.cameras()] + [k.key for k in emb.state_keys()]:
            if key not in batch:
                optional = any(c.key == key and c.optional for c in emb.cameras())
                if optional:
                    continue
                have = sorted(k for k in batch if k.startswith("observation"))
                raise KeyError(
                    f"plug_vla embodiment {emb.name} needs {key!r}; the robot gives {have} "
                    "(rename the robot's cameras, or pass --rename_map)"
                )
            v = batch[key]
            v = v.detach().cpu().numpy() if isinstance(v, Tensor) else np.asarray(v)
            raw[key] = v[0] if v.ndim and v.shape[0] == 1 and v.ndim in (2, 4) else v
        for k in emb.state_keys():
            if k.key in raw and raw[k.key].shape[-1] != k.dim:
                raise ValueError(
                    f"{k.key}: the robot gives {raw[k.key].shape[-1]} values, embodiment {emb.name} "
                    f"declares {k.dim}"
                )
        return raw

    def _instruction_of(self, batch: dict[str, Any]) -> str:
        if self.config.instruction:
            return self.config.instruction
        task = batch.get("task", "")
        return str(task[0] if isinstance(task, (list, tuple)) and task else task)

    def _predict(self, _obs: Any, prefix: Tensor | None, weights: Tensor | None) -> Tensor:
        """The executor's predictor: one raw-space chunk (1, H, D) for the current observation.

        RTC inpaints in the head's normalized space, so the previous chunk's tail is normalized
        before it goes in and the new chunk decoded after (state-independent decode only)."""
        if prefix is None:
            return torch.as_tensor(self.vla.predict_action(self._raw, self._instruction)).float()[None]
        emb = self.vla.embodiment
        if any(a.relative_to for a in emb.action_keys()):
            raise ValueError(f"rtc: embodiment {emb.name} has relative actions; use chunk_mode=replan")
        obs = emb.encode_env(self._raw, self._instruction)
        prefix_n = self._normalize_actions(prefix)
        chunk = self.vla.predict_chunk(obs, prefix_actions=prefix_n, prefix_weights=weights)
        return torch.as_tensor(emb.decode(chunk)).float()

    def _normalize_actions(self, actions: Tensor) -> Tensor:
        emb = self.vla.embodiment
        norms = emb.require_stats()
        parts, i = [], 0
        for vk in emb.action_keys():
            part = actions[..., i : i + vk.dim].float()
            i += vk.dim
            parts.append(norms[f"action:{vk.slice_name}"](emb.to_model_space(vk, part, None)))
        return torch.cat(parts, -1)

    # -- PreTrainedPolicy --------------------------------------------------------------------------
    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        self._raw = self._raw_obs(batch)
        self._instruction = self._instruction_of(batch)
        t = self.executor.t
        a = self.executor(None).float().reshape(1, -1)
        fault = self._faults.get(t)
        if fault == "nan":
            a = torch.full_like(a, float("nan"))
        elif fault == "far":
            a = a + 10.0
        return a

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        self._raw = self._raw_obs(batch)
        self._instruction = self._instruction_of(batch)
        return self._predict(None, None, None)

    def reset(self) -> None:
        self.executor.reset()

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict | None]:
        raise NotImplementedError("plug_vla policies train with `plug-vla train`, not lerobot-train")

    def get_optim_params(self) -> dict:
        return {"params": [p for p in self.parameters() if p.requires_grad]}
