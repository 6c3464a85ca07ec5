"""Chunk execution on the server: ``plug-vla serve --chunking mode=ensemble ...``.

Without ``--chunking`` the server answers every request with the policy's whole chunk (H, D) and
the client decides how much of it to run. With it, each connection gets its own
``plug_vla.heads.chunking.ChunkExecutor`` (the same one ``plug-vla eval`` runs), and each request is
one *replan*: the reply's ``actions`` are the K = ``execute`` actions the client should run next,
stitched from the chunks this connection has seen so far:

- ``replan``: the first K actions of the new chunk (with ``delay=N``, the first N of them still come
  from the previous chunk, as they would have run while the new one was computed);
- ``ensemble``: for each of the next K steps, ACT's weighted mean of every chunk covering it,
  weights ``exp(-ensemble_decay * i)`` with i = 0 for the oldest, normalized to 1.

So the client runs every action of a reply, then asks again. ``rtc`` is refused: it inpaints the
old chunk inside the head, before the model has produced anything, which a filter on the served
chunk cannot do. The stitching runs before ``--safety`` (the filter sees what is executed).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch

from plug_vla.heads.chunking import ChunkExecution


class ChunkStitch:
    """One connection's executor: ``(chunk (H, D), raw_obs) -> the next K actions (K, D)``."""

    def __init__(self, chunking: ChunkExecution, horizon: int) -> None:
        self._fresh: torch.Tensor | None = None
        self.executor = chunking.executor(self._take, horizon)
        self.execute = self.executor.execute
        self.last_report: dict[str, Any] | None = None

    def _take(self, obs: Any, prefix: Any, weights: Any) -> torch.Tensor:
        if self._fresh is None:  # would mean the executor asked twice in one request
            raise RuntimeError("chunk execution asked for a second chunk within one request")
        chunk, self._fresh = self._fresh, None
        return chunk

    def __call__(self, actions: np.ndarray, raw_obs: Mapping[str, np.ndarray]) -> np.ndarray:
        self._fresh = torch.as_tensor(np.asarray(actions, dtype=np.float64))[None]  # (1, H, D)
        out = [self.executor(raw_obs)[0] for _ in range(self.execute)]
        self._fresh = None
        return torch.stack(out).numpy().astype(np.float32)


class Chain:
    """Filters applied in order; ``last_report`` is the last one's that has one (the safety filter)."""

    def __init__(self, *filters: Callable[..., np.ndarray]) -> None:
        self.filters = filters

    @property
    def last_report(self) -> dict[str, Any] | None:
        for f in reversed(self.filters):
            report = getattr(f, "last_report", None)
            if report is not None:
                return report
        return None

    def __call__(self, actions: np.ndarray, raw_obs: Mapping[str, np.ndarray]) -> np.ndarray:
        for f in self.filters:
            actions = f(actions, raw_obs)
        return actions


def chunk_factory(
    chunking: ChunkExecution | None,
    horizon: int,
    safety: Callable[[], Callable[..., np.ndarray]] | None = None,
) -> Callable[[], Callable[..., np.ndarray]] | None:
    """Per-connection filters: the stitching (when ``chunking`` is given), then the safety filter."""
    from plug_vla.core.config import ConfigError

    if chunking is None:
        return safety
    if chunking.mode == "rtc":
        raise ConfigError(
            "--chunking mode=rtc: real-time chunking inpaints the previous chunk inside the head, which the "
            "server cannot do to an already predicted chunk; use mode=replan or mode=ensemble, or run RTC "
            "in-process (plug-vla eval chunking.mode=rtc)"
        )
    try:
        chunking.steps(horizon)  # execute + delay must fit the horizon: fail at startup
    except ValueError as e:
        raise ConfigError(f"--chunking: {e}") from None

    def factory() -> Callable[..., np.ndarray]:
        stitch = ChunkStitch(chunking, horizon)
        return stitch if safety is None else Chain(stitch, safety())

    return factory
