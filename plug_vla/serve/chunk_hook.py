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

- ``rtc``: the head inpaints the previous chunk's unexecuted tail while it predicts the new one, so
  it cannot work on an already predicted chunk: the connection's executor then runs the policy
  itself (``ChunkPlan``: the evaluation actor ``plug-vla eval chunking.mode=rtc`` runs, the old
  tail taken back to model space against the request's state), and the reply is its next K actions.

So the client runs every action of a reply, then asks again. The stitching runs before ``--safety``
(the filter sees what is executed).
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


class ChunkPlan:
    """One connection's RTC executor around the policy: ``plan(raw_obs, prompt) -> (K, D)``.

    The server calls ``plan`` instead of ``predict_action`` (``PolicyServer._infer``): the prediction
    happens inside the executor, with the previous reply's unexecuted tail as the head's prefix."""

    def __init__(
        self, policy: Any, chunking: ChunkExecution, safety: Callable[..., np.ndarray] | None
    ) -> None:
        from plug_vla.evaluation.evaluate import PolicyActor

        self.actor = PolicyActor(policy, chunking)
        self.execute = self.actor.executor.execute
        self.safety = safety

    @property
    def last_report(self) -> dict[str, Any] | None:
        return getattr(self.safety, "last_report", None)

    def plan(self, raw_obs: Mapping[str, np.ndarray], prompt: str) -> np.ndarray:
        self.actor.told = prompt
        out = torch.stack([self.actor.executor(dict(raw_obs))[0] for _ in range(self.execute)])
        actions = out.numpy().astype(np.float32)
        return actions if self.safety is None else np.asarray(self.safety(actions, raw_obs))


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
    policy: Any = None,
) -> Callable[[], Any] | None:
    """Per-connection filters: the stitching (when ``chunking`` is given), then the safety filter;
    for ``rtc`` a ``ChunkPlan`` around ``policy`` (which it needs)."""
    from plug_vla.core.config import ConfigError

    if chunking is None:
        return safety
    try:
        chunking.steps(horizon)  # execute + delay must fit the horizon: fail at startup
    except ValueError as e:
        raise ConfigError(f"--chunking: {e}") from None
    if chunking.mode == "rtc":
        if policy is None or not hasattr(policy, "predict_chunk"):
            raise ConfigError(
                "--chunking mode=rtc: real-time chunking inpaints the previous chunk inside the head, so the "
                "server needs the policy in process (a VLAPolicy); use mode=replan or mode=ensemble otherwise"
            )

        def plan() -> ChunkPlan:
            return ChunkPlan(policy, chunking, safety() if safety is not None else None)

        return plan

    def factory() -> Callable[..., np.ndarray]:
        stitch = ChunkStitch(chunking, horizon)
        return stitch if safety is None else Chain(stitch, safety())

    return factory
