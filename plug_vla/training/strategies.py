"""Lightning strategies from recipe data: ``trainer.strategy`` is a name or a mapping.

A name (``auto``, ``ddp``, ``fsdp``, ``deepspeed_stage_2``) goes to ``lightning.Trainer`` as it is.
A mapping names the strategy class and its arguments, so recipes can say what a name cannot::

    strategy:
      name: fsdp                      # ddp | fsdp | deepspeed
      sharding_strategy: SHARD_GRAD_OP
      state_dict_type: sharded
      auto_wrap: [transformers.models.qwen3_vl.modeling_qwen3_vl.Qwen3VLTextDecoderLayer]
      activation_checkpointing: []    # module classes, as auto_wrap
      timeout_s: 1800                 # process-group timeout

Module classes are import paths, so ``plug-vla validate`` checks them without building a model;
``check_wrapped`` then fails a run whose model contains none of a listed class (a recipe whose
backbone was swapped would otherwise shard at the root only, silently).
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Mapping
from datetime import timedelta
from typing import Any

from torch import nn

from plug_vla.core.config import ConfigError
from plug_vla.core.registry import did_you_mean

CLASSES = {"ddp": "DDPStrategy", "fsdp": "FSDPStrategy", "deepspeed": "DeepSpeedStrategy"}
CLASS_KEYS = ("auto_wrap", "activation_checkpointing")


def import_class(path: str, where: str) -> type:
    module, _, name = str(path).rpartition(".")
    if not module:
        raise ConfigError(f"{where}: {path!r} is not an import path (package.module.Class)")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise ConfigError(f"{where}: cannot import {path!r} ({e})") from None
    if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
        raise ConfigError(f"{where}: {path!r} is not a torch.nn.Module class")
    return cls


def strategy_kwargs(spec: Mapping[str, Any], where: str = "trainer.strategy") -> tuple[str, dict[str, Any]]:
    """(strategy name, constructor kwargs) with module classes imported; nothing is built."""
    spec = dict(spec)
    name = spec.pop("name", None)
    if name not in CLASSES:
        raise ConfigError(
            f"{where}.name: {name!r} is not one of {list(CLASSES)}.{did_you_mean(str(name), list(CLASSES))}"
        )
    if name == "deepspeed" and importlib.util.find_spec("deepspeed") is None:
        raise ConfigError(
            f"{where}: Lightning's DeepSpeed strategy needs the deepspeed package (pip install deepspeed)"
        )
    kw: dict[str, Any] = {}
    for key in CLASS_KEYS:
        paths = spec.pop(key, None)
        if paths:
            classes = {import_class(p, f"{where}.{key}[{i}]") for i, p in enumerate(paths)}
            kw["auto_wrap_policy" if key == "auto_wrap" else "activation_checkpointing_policy"] = classes
    timeout = spec.pop("timeout_s", None)
    if timeout is not None:
        kw["timeout"] = timedelta(seconds=float(timeout))
    kw.update(spec)
    return str(name), kw


def make_strategy(spec: Any, where: str = "trainer.strategy") -> Any:
    """A strategy name passes through; a mapping becomes the strategy object."""
    if spec is None or isinstance(spec, str):
        return spec or "auto"
    if not isinstance(spec, Mapping):
        raise ConfigError(f"{where}: expected a strategy name or a mapping with name: ..., got {spec!r}")
    name, kw = strategy_kwargs(spec, where)
    from lightning.pytorch import strategies

    cls = getattr(strategies, CLASSES[name])
    try:
        return cls(**kw)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {CLASSES[name]}: {e}") from None


def check_wrapped(spec: Any, model: nn.Module, where: str = "trainer.strategy") -> None:
    """Every module class a strategy mapping lists must occur in the model."""
    if not isinstance(spec, Mapping):
        return
    present = {type(m) for m in model.modules()}
    for key in CLASS_KEYS:
        for i, path in enumerate(spec.get(key) or []):
            cls = import_class(path, f"{where}.{key}[{i}]")
            if cls not in present:
                raise ConfigError(
                    f"{where}.{key}[{i}]: the model has no {cls.__name__} module (was the backbone changed? "
                    "list the new backbone's layer classes)"
                )
