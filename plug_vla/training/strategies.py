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

DDP and parameters that get no gradient: PyTorch's DDP with ``find_unused_parameters=False`` fails
at the second step when some parameter got no gradient in the first (the LM head of a VLM backbone
when VLM co-training is off). ``find_unused_parameters: auto`` (the default for ``ddp``) runs one
probe step before DDP wraps the model, on a batch of the training data with every RNG and buffer
restored afterwards, and turns DDP's search on only when some trainable parameter gets no gradient
(Lightning's own advice, ``find_unused_parameters=True``); the log names them. ``false`` with such
parameters fails before training with their names; ``true`` skips the probe.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import importlib.util
import logging
import random
from collections.abc import Iterator, Mapping
from datetime import timedelta
from typing import Any

import numpy as np
import torch
from torch import nn

from plug_vla.core.config import ConfigError
from plug_vla.core.registry import did_you_mean

CLASSES = {"ddp": "DDPStrategy", "fsdp": "FSDPStrategy", "deepspeed": "DeepSpeedStrategy"}
CLASS_KEYS = ("auto_wrap", "activation_checkpointing")
AUTO = "auto"

log = logging.getLogger(__name__)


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
    """A strategy name passes through (``ddp`` becomes the DDP strategy that finds unused
    parameters itself); a mapping becomes the strategy object."""
    if spec == "ddp":
        spec = {"name": "ddp"}
    if spec is None or isinstance(spec, str):
        return spec or "auto"
    if not isinstance(spec, Mapping):
        raise ConfigError(f"{where}: expected a strategy name or a mapping with name: ..., got {spec!r}")
    name, kw = strategy_kwargs(spec, where)
    from lightning.pytorch import strategies

    cls = getattr(strategies, CLASSES[name])
    if name == "ddp":
        cls = ddp_strategy_class()
        unused = kw.pop("find_unused_parameters", AUTO)
        if unused not in (AUTO, True, False, None):
            raise ConfigError(f"{where}.find_unused_parameters: expected auto, true or false, got {unused!r}")
        kw["find_unused"] = AUTO if unused is None else unused
    try:
        return cls(**kw)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {CLASSES[name]}: {e}") from None


# -- DDP and parameters without a gradient ---------------------------------------------------------
@contextlib.contextmanager
def _nothing_changes(module: nn.Module, device: torch.device) -> Iterator[None]:
    """Python, NumPy and torch (CPU and ``device``) RNG, the module's buffers (batch-norm
    statistics), its mode and its logging are as before when this exits: a probe step leaves the
    run exactly as it would have been without it."""
    py, npy = random.getstate(), np.random.get_state()
    buffers = {n: b.detach().clone() for n, b in module.named_buffers()}
    was_training = module.training
    devices = [device.index or 0] if device.type == "cuda" else []
    had_log = "log" in vars(module), "log_dict" in vars(module)
    module.log = module.log_dict = lambda *a, **k: None  # type: ignore[method-assign]  # not inside a loop
    try:
        with torch.random.fork_rng(devices=devices):
            module.train()
            yield
    finally:
        random.setstate(py)
        np.random.set_state(npy)
        with torch.no_grad():
            for n, b in module.named_buffers():
                if n in buffers:
                    b.copy_(buffers[n])
        module.train(was_training)
        if not had_log[0]:
            del module.log
        if not had_log[1]:
            del module.log_dict


def unused_parameters(module: Any, batch: Any) -> list[str] | None:
    """Names of the trainable parameters that get no gradient from ``training_step(batch)``, or None
    when the step gives no loss to look at (a skipped step, manual optimization). Nothing is
    accumulated into ``.grad``; the caller restores RNG and buffers (``_nothing_changes``)."""
    out = module.training_step(batch, 0)
    loss = out.get("loss") if isinstance(out, Mapping) else out
    if not isinstance(loss, torch.Tensor) or not loss.requires_grad:
        return None
    named = [(n, p) for n, p in module.named_parameters() if p.requires_grad]
    grads = torch.autograd.grad(loss, [p for _, p in named], allow_unused=True)
    return [n for (n, _), g in zip(named, grads, strict=True) if g is None]


@functools.cache
def ddp_strategy_class() -> type:
    """Lightning's DDPStrategy, choosing ``find_unused_parameters`` from a probe step (module doc).

    Built on first use so that importing this module (``plug-vla validate``) stays light."""
    from lightning.pytorch.strategies import DDPStrategy

    class AutoUnusedDDPStrategy(DDPStrategy):
        def __init__(self, *args: Any, find_unused: bool | str = AUTO, **kwargs: Any) -> None:
            if find_unused is True:
                kwargs["find_unused_parameters"] = True
            super().__init__(*args, **kwargs)
            self.find_unused = find_unused
            self.unused: list[str] | None = None  # what the probe found (None: no probe ran)

        def configure_ddp(self) -> None:
            if self.find_unused is not True and not self._ddp_kwargs.get("static_graph"):
                self._decide_unused()
            super().configure_ddp()

        def _probe_batch(self) -> Any:
            trainer = self.lightning_module.trainer
            loader = trainer.fit_loop._data_source.dataloader()
            item = next(iter(loader))
            from lightning.pytorch.utilities import CombinedLoader

            if isinstance(loader, CombinedLoader):  # (batch, batch_idx, dataloader_idx)
                item = item[0]
            return self.batch_to_device(item)

        def _decide_unused(self) -> None:
            module = self.lightning_module
            names: list[str] | None = None
            if module.automatic_optimization:
                with _nothing_changes(module, self.root_device), self.precision_plugin.train_step_context():
                    names = unused_parameters(module, self._probe_batch())
            flag = torch.tensor([1 if names is None or names else 0], device=self.root_device)
            if torch.distributed.is_available() and torch.distributed.is_initialized():
                torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)  # any rank's
            self.unused = names
            found = bool(flag.item())
            shown = ", ".join((names or [])[:5]) + (
                f" and {len(names) - 5} more" if len(names or []) > 5 else ""
            )
            if found and self.find_unused is False:
                raise ConfigError(
                    "trainer.strategy.find_unused_parameters is false, but "
                    + (
                        f"{len(names)} trainable parameters get no gradient in a training step ({shown})"
                        if names
                        else "some rank's probe step found parameters without a gradient"
                    )
                    + "; DDP would fail at the second step. Set it to auto (or true), or freeze them"
                )
            self._ddp_kwargs["find_unused_parameters"] = found
            if self.global_rank != 0:
                return
            if names is None:
                log.warning("ddp: the probe step gave no loss to check; find_unused_parameters=True")
            elif names:
                log.warning(
                    "ddp: %d trainable parameters get no gradient in a training step (%s): "
                    "find_unused_parameters=True (DDP looks for them every step)",
                    len(names),
                    shown,
                )
            elif found:
                log.warning(
                    "ddp: another rank's probe step found parameters without a gradient: "
                    "find_unused_parameters=True"
                )
            else:
                log.info("ddp: every trainable parameter gets a gradient: find_unused_parameters=False")

    return AutoUnusedDDPStrategy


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
