"""A robot declared entirely in YAML: a new robot needs no Python.

``spec`` is a path to a YAML file or the same mapping inline::

    fps: 30                      # optional, informational
    cameras:
      - {name: front, key: observation.images.front, shape: [3, 480, 640]}
      - {name: wrist, key: observation.images.wrist, shape: [3, 240, 320], optional: true}
    state:
      - {key: observation.state, dim: 8, norm: mean_std, rotation: quat_xyzw, rot_start: 3}
    action:
      - {key: action, dim: 7, norm: q01_q99, relative_to: observation.state}
      - {key: action, dim: 1, start: 7, norm: identity}          # binary gripper
      - {key: action.gripper, dim: 1, norm: "0/100"}             # fixed range, GalaxeaVLA style

Every field of ``CameraKey`` / ``VectorKey`` is accepted; an unknown field fails with its path
(``action[1].nrom: unknown key ... Did you mean 'norm'?``). Once loaded, the spec is kept inline in
the config, so a saved policy directory does not depend on the YAML file still being there.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from plug_vla.core.config import ConfigError
from plug_vla.embodiments.base import (
    CameraKey,
    DeclaredConfig,
    Embodiment,
    VectorKey,
    camera_keys,
    vector_keys,
)

SPEC_FIELDS = ("cameras", "state", "action", "fps", "name", "description")


@dataclass
class CustomEmbodimentConfig(DeclaredConfig):
    spec: str | dict[str, Any] | None = None


def load_spec(spec: str | Mapping[str, Any] | None) -> dict[str, Any]:
    """YAML path or mapping -> plain dict with the known top-level fields checked."""
    if spec is None:
        return {}
    if isinstance(spec, str):
        path = Path(spec).expanduser()
        if not path.is_file():
            raise ConfigError(f"embodiment.spec: no such file {str(path)!r}")
        data = yaml.safe_load(path.read_text()) or {}
        where = str(path)
    else:
        data, where = dict(spec), "embodiment.spec"
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping with cameras/state/action, got {type(data).__name__}")
    unknown = sorted(set(data) - set(SPEC_FIELDS))
    if unknown:
        raise ConfigError(f"{where}: unknown top-level keys {unknown}; known: {', '.join(SPEC_FIELDS)}")
    return dict(data)


class CustomEmbodiment(Embodiment):
    """A robot declared entirely in YAML (cameras, state and action keys): no Python needed."""

    Config = CustomEmbodimentConfig

    def __init__(
        self, config: CustomEmbodimentConfig, stats: Mapping[str, Mapping[str, Any]] | None = None
    ) -> None:
        spec = load_spec(config.spec)
        cams = spec.get("cameras", config.cameras)
        state = spec.get("state", config.state)
        action = spec.get("action", config.action)
        if not state or not action:
            raise ConfigError("embodiment (custom): the spec must declare state and action keys")
        self._cameras = camera_keys(cams or [], where="cameras")
        self._state = vector_keys(state, where="state")
        self._action = vector_keys(action, where="action")
        self._label = str(spec.get("name") or "custom")
        if spec.get("fps") is not None:
            self.fps = float(spec["fps"])  # type: ignore[misc]
        if spec:  # keep the declaration inline: the policy directory records the config
            config.spec = spec
        super().__init__(config, stats)

    @property
    def name(self) -> str:
        return f"custom:{self._label}"

    def cameras(self) -> Sequence[CameraKey]:
        return [
            self.cam(c.name, c.key, c.shape, flip=c.flip, optional=c.optional, flip_dataset=c.flip_dataset)
            for c in self._cameras
        ]

    def state_keys(self) -> Sequence[VectorKey]:
        return self._state

    def action_keys(self) -> Sequence[VectorKey]:
        return self._action
