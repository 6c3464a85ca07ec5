"""Fault injection for the tests that prove the NaN guards end to end (docs/FAULTS.md).

``PLUG_VLA_FAULT_NAN_AT=<step>`` makes ``train`` add :class:`NaNFault`, which puts a NaN into the
first sample's state at that optimizer step. It is a callback, not a branch in the policy's
training step, so the model holds no test code and a normal run never carries it.
"""

from __future__ import annotations

import logging
import os
from typing import Any

import lightning as L

from plug_vla.core.contracts import split_cotrain_batch

log = logging.getLogger(__name__)

ENV = "PLUG_VLA_FAULT_NAN_AT"


class NaNFault(L.Callback):
    """A NaN in sample 0's first state key at optimizer step ``at`` (1-based, as checkpoints and
    logs count); the batch tensor is replaced, not written into, so the loader's copy stays clean."""

    def __init__(self, at: int) -> None:
        self.at = int(at)

    def on_train_batch_start(
        self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int
    ) -> None:
        step = int(trainer.global_step) + 1
        if step != self.at:
            return
        vla, _ = split_cotrain_batch(batch)
        key = next(k.key for k in pl_module.embodiment.state_keys() if k.key in vla)
        x = vla[key].clone()
        x[0] = float("nan")
        vla[key] = x  # type: ignore[index]
        log.warning("fault injection: NaN in %s of sample 0 at step %d", key, step)


def fault_callbacks() -> list[L.Callback]:
    """The fault callbacks the environment asks for (none in a normal run)."""
    at = os.environ.get(ENV)
    return [NaNFault(int(at))] if at else []
