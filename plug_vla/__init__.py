"""plug_vla: Vision-Language-Action policies composed from registered components.

The names below are the public API: what a plugin author (a backbone, head, embodiment or sim in its
own package) or a script needs, importable as ``from plug_vla import Head``. They load on first use,
so ``import plug_vla`` stays cheap (no torch) for the CLI's help and the registry's entry points.
docs/ARCHITECTURE.md lists them by layer.
"""

from __future__ import annotations

import importlib
from typing import Any

# name -> module that defines it, bottom layer first
_API: dict[str, str] = {
    # core: the contracts between stages, config binding, the registries
    "CameraSpec": "plug_vla.core.contracts",
    "Schema": "plug_vla.core.contracts",
    "Observation": "plug_vla.core.contracts",
    "ActionTarget": "plug_vla.core.contracts",
    "Features": "plug_vla.core.contracts",
    "ActionChunk": "plug_vla.core.contracts",
    "HeadLoss": "plug_vla.core.contracts",
    "ContractError": "plug_vla.core.contracts",
    "bind": "plug_vla.core.config",
    "ConfigError": "plug_vla.core.config",
    "REGISTRIES": "plug_vla.core.registry",
    "RegistryError": "plug_vla.core.registry",
    # components: the base classes a plugin subclasses
    "Backbone": "plug_vla.backbones.base",
    "Preprocessing": "plug_vla.backbones.base",
    "Head": "plug_vla.heads.base",
    "HeadSpec": "plug_vla.heads.base",
    "Embodiment": "plug_vla.embodiments.base",
    "EmbodimentConfig": "plug_vla.embodiments.base",
    "CameraKey": "plug_vla.embodiments.base",
    "VectorKey": "plug_vla.embodiments.base",
    "SimEnv": "plug_vla.sims.base",
    "StepInfo": "plug_vla.sims.base",
    "TaskSpec": "plug_vla.sims.base",
    # composition: a recipe -> a policy
    "compose_recipe": "plug_vla.compose.recipes",
    "resolve": "plug_vla.compose.recipes",
    "build_policy": "plug_vla.compose.build",
    "VLAPolicy": "plug_vla.compose.policy",
    # training / evaluation
    "train": "plug_vla.training.train",
    "validate_recipe": "plug_vla.training.validate",
    "make_sim": "plug_vla.evaluation.evaluate",
}

__all__ = sorted(_API)


def __getattr__(name: str) -> Any:
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'plug_vla' has no attribute {name!r} (public names: plug_vla.__all__)")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
