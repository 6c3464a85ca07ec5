"""A whole training step replayed as one CUDA graph: forward, backward, gradient clip, optimizer.

Why: with the backbone frozen, a VLA training step is a few thousand small kernels, and in eager
mode the host (Python, autograd, launches) takes longer than the GPU. Capturing the step once and
replaying it leaves only the GPU's own time (PyTorch's "whole-network capture").

What the step function must keep (tests check it on the CPU with a dispatch recorder): fixed
shapes, no host syncs and no tensors made from Python data inside it, random numbers drawn by the
caller into the batch (the flow noise and time, say). The optimizer must be capturable
(``torch.optim.AdamW(..., fused=True, capturable=True)``); its learning rate is baked into the
graph unless the param group holds it as a tensor.

The warm-up steps that capture needs (autotuning, allocator, optimizer state) are undone: the
trained parameters are restored and the optimizer state zeroed in place, which for the Adam family
equals a fresh state. So the first replay is the first step, as in eager training.

On a CPU, or with ``enabled=False``, the same step runs eagerly: one code path serves both.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from typing import Any

import torch
from torch import Tensor

__all__ = ["GraphedTrainStep"]


class GraphedTrainStep:
    """``step(batch) -> loss``: ``loss_fn(batch)`` backpropagated, gradients clipped to
    ``clip_norm`` (if given), ``optimizer`` stepped. ``batch`` maps names to device tensors of the
    same shapes every call (copied into static buffers before each replay)."""

    def __init__(
        self,
        loss_fn: Callable[[Mapping[str, Tensor]], Tensor],
        params: Sequence[Tensor],
        optimizer: torch.optim.Optimizer,
        *,
        clip_norm: float | None = None,
        warmup: int = 3,
        enabled: bool | None = None,
    ) -> None:
        self.loss_fn, self.params, self.opt = loss_fn, list(params), optimizer
        self.clip_norm, self.warmup = clip_norm, warmup
        dev = self.params[0].device if self.params else torch.device("cpu")
        self.enabled = (dev.type == "cuda") if enabled is None else enabled
        if self.enabled and dev.type != "cuda":
            raise ValueError("GraphedTrainStep: CUDA graphs need the parameters on a CUDA device")
        self.graph: Any = None
        self.static: dict[str, Tensor] = {}
        self.loss: Tensor | None = None
        self._sig: dict[str, tuple[tuple[int, ...], torch.dtype]] | None = None

    # -- one eager step: what the graph records ------------------------------------------------
    def _body(self, batch: Mapping[str, Tensor]) -> Tensor:
        loss = self.loss_fn(batch)
        loss.backward()
        if self.clip_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.params, self.clip_norm, foreach=True)
        self.opt.step()
        return loss.detach()

    def _eager(self, batch: Mapping[str, Tensor]) -> Tensor:
        loss = self._body(batch)
        self.opt.zero_grad(set_to_none=True)
        return loss

    def warm_and_restore(self, batch: Mapping[str, Tensor]) -> None:
        """Run ``warmup`` steps (on a side stream on CUDA), then put the trained parameters back and
        zero the optimizer state in place: afterwards the model trains as if they never ran."""
        saved = [p.detach().clone() for p in self.params]
        side = torch.cuda.Stream() if self.enabled else None
        if side is not None:
            side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side) if side is not None else nullcontext():
            for _ in range(self.warmup):
                self._eager(batch)
        if side is not None:
            torch.cuda.current_stream().wait_stream(side)
        with torch.no_grad():
            for p, s in zip(self.params, saved, strict=True):
                p.copy_(s)
            for state in self.opt.state.values():
                for v in state.values():
                    if isinstance(v, Tensor):
                        v.zero_()

    def _capture(self, batch: Mapping[str, Tensor]) -> None:
        self.static = {k: v.detach().clone() for k, v in batch.items()}
        self.warm_and_restore(self.static)
        self.opt.zero_grad(set_to_none=True)  # the graph's backward allocates the gradients it owns
        g = torch.cuda.CUDAGraph()
        with torch.cuda.graph(g):
            self.loss = self._body(self.static)
        self.graph = g

    def _check(self, batch: Mapping[str, Tensor]) -> None:
        """The captured graph reads fixed buffers: every batch must match the first one (checked in
        eager mode too, so a CPU run fails where a GPU run would)."""
        sig = {k: (tuple(v.shape), v.dtype) for k, v in batch.items()}
        if self._sig is None:
            self._sig = sig
            return
        if sig.keys() != self._sig.keys():
            raise ValueError(
                f"GraphedTrainStep: batch keys {sorted(sig)} differ from the first batch's {sorted(self._sig)}"
            )
        for k, (shape, dtype) in sig.items():
            if (shape, dtype) != self._sig[k]:
                s_shape, s_dtype = self._sig[k]
                raise ValueError(
                    f"GraphedTrainStep: batch[{k!r}] is {shape} {dtype}, the first batch had {s_shape} {s_dtype} "
                    "(the graph's shapes are fixed: drop or pad the last batch)"
                )

    def __call__(self, batch: Mapping[str, Tensor]) -> Tensor:
        self._check(batch)
        if not self.enabled:
            return self._eager(batch)
        if self.graph is None:
            self._capture(batch)
        for k, v in batch.items():
            self.static[k].copy_(v, non_blocking=True)
        self.graph.replay()
        assert self.loss is not None
        return self.loss
