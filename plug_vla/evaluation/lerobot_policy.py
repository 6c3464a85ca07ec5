"""lerobot-trained policies (ACT, Diffusion Policy, ...) in plug_vla's evaluation harness.

``plug-vla eval <dir>`` loads ``<dir>`` with lerobot's own code when it is a lerobot policy
directory (``config.json`` with lerobot's ``type`` key, as ``lerobot-train`` writes under
``checkpoints/<step>/pretrained_model``): its policy class, its saved pre/post-processors
(normalization included), ``select_action`` one step at a time. The harness, seeds, actors and
tables are the same as for plug_vla policies, so a baseline row differs from ours only in the
policy. Observations arrive in the sim's dataset keys, which are the keys a dataset recorded from
that sim (and so the lerobot policy) uses; a missing key fails before any episode.

The lerobot policy keeps its own action queue / temporal ensembling / observation history: it is
served to the harness as a one-step "chunk", and ``head.reset()`` (called by the harness at every
episode start) resets the lerobot policy and its processors.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def is_lerobot_policy_dir(path: str | Path) -> bool:
    cfg = Path(path) / "config.json"
    if not cfg.exists():
        return False
    data = json.loads(cfg.read_text())
    return "type" in data and not str(data.get("format", "")).startswith("plug_vla")


class _Head:
    """What the harness asks of a head: a horizon and a per-episode reset."""

    horizon = 1

    def __init__(self, owner: LerobotPolicy) -> None:
        self.owner = owner

    def reset(self) -> None:
        self.owner.reset()


class _Camera:
    def __init__(self, key: str) -> None:
        self.key, self.name = key, key.removeprefix("observation.images.")


class _Embodiment:
    """The cameras the blank-camera control zeroes (the lerobot policy's visual inputs)."""

    def __init__(self, keys: list[str]) -> None:
        self._cams = [_Camera(k) for k in keys]

    def cameras(self) -> list[_Camera]:
        return list(self._cams)


class LerobotPolicy:
    """A lerobot policy directory behind the harness's ``predict_action(raw_obs, instruction)``."""

    meta = None  # no plug_vla recipe: sim, chunking and seeds come from the command line
    training = False

    def __init__(self, path: str | Path, device: str = "cpu") -> None:
        from lerobot.configs import FeatureType, PreTrainedConfig
        from lerobot.policies import get_policy_class, make_pre_post_processors

        self.path = Path(path)
        cfg = PreTrainedConfig.from_pretrained(self.path)
        cfg.device = device
        self.config = cfg
        self.policy = get_policy_class(cfg.type).from_pretrained(self.path, config=cfg)
        self.policy.eval()
        self.pre, self.post = make_pre_post_processors(
            cfg,
            pretrained_path=str(self.path),
            preprocessor_overrides={"device_processor": {"device": device}},
        )
        self.device = device
        self.inputs = list(cfg.input_features)
        visual = [k for k, f in cfg.input_features.items() if f.type is FeatureType.VISUAL]
        self.embodiment = _Embodiment(visual)
        self.head = _Head(self)
        self.name = f"lerobot {cfg.type}"

    def check_sim(self, env: Any) -> None:
        """Every input the policy was trained on must be an observation key of the sim."""
        from plug_vla.core.config import ConfigError

        have = set(env.lerobot_features())
        missing = [k for k in self.inputs if k not in have]
        if missing:
            raise ConfigError(
                f"{self.path}: lerobot {self.config.type} policy needs {missing}; sim gives {sorted(have)}"
            )

    def reset(self) -> None:
        self.policy.reset()
        self.pre.reset()
        self.post.reset()

    def predict_action(self, raw_obs: dict[str, Any], instruction: str) -> np.ndarray:
        import torch
        from lerobot.policies.utils import prepare_observation_for_inference

        frame = {k: np.ascontiguousarray(np.asarray(raw_obs[k])) for k in self.inputs}
        with torch.inference_mode():
            obs = prepare_observation_for_inference(frame, torch.device(self.device), instruction, None)
            action = self.post(self.policy.select_action(self.pre(obs)))
        return action.detach().cpu().float().numpy().reshape(1, -1)  # a one-step chunk (1, D)


def eval_policy_path(path: str | Path) -> tuple[Path, str]:
    """What ``plug-vla eval <path>`` evaluates, and how a run directory was resolved: a lerobot
    policy directory as given; a plug_vla policy directory, checkpoint or run directory through
    ``plug_vla.compose.load`` (a run: its final policy/, else its latest verified checkpoint)."""
    if is_lerobot_policy_dir(path):
        return Path(path), ""
    from plug_vla.compose.load import resolve_policy_path

    src = resolve_policy_path(path)
    return src.path, src.note


def load_eval_policy(path: str | Path) -> Any:
    """A plug_vla policy directory or training checkpoint -> VLAPolicy; a lerobot one -> LerobotPolicy."""
    if is_lerobot_policy_dir(path):
        return LerobotPolicy(path)
    from plug_vla.compose.load import load_policy

    return load_policy(path)
