"""Executing action chunks: replanning, temporal ensembling, real-time chunking; a jerk metric.

Every head predicts H actions at once; a controller runs some of them and asks again. How it
stitches chunks decides how smooth the robot moves (jerky chunk boundaries are a common complaint
with chunked policies):

- ``replan``: run the first ``execute`` actions of each chunk, then predict a new one.
- ``ensemble`` (ACT): predict every ``execute`` steps and average all chunks that cover the
  current step with weights ``exp(-decay * i)``, i = 0 for the oldest prediction.
- ``rtc`` (real-time chunking, for flow heads): like ``replan``, but the previous chunk's
  unexecuted actions go to the head as ``prefix_actions`` with weights that are 1 for the ``delay``
  steps that run while the new chunk is computed and then decay to 0, so the new chunk continues
  the old one instead of jumping.

``delay`` models inference latency in this synchronous loop: the ``delay`` actions after a replan
still come from the old chunk (they would run while the robot waits), in replan and rtc modes.

``ChunkExecution`` is the one typed option every command reads (``eval.chunking`` in a recipe,
``chunking.mode=ensemble`` on the ``plug-vla eval`` line, the demo's evaluation, ``--chunking
mode=ensemble`` on ``plug-vla serve`` and ``plug-vla predict``); ``executor()`` turns it into a
``ChunkExecutor`` over any predictor, so the commands cannot disagree on what a mode means.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

# predict(obs, prefix_actions (B, H, D) | None, prefix_weights (H,) | None) -> chunk (B, H, D)
Predictor = Callable[[Any, Tensor | None, Tensor | None], Tensor]
Schedule = Literal["exp", "linear", "ones"]
Mode = Literal["replan", "ensemble", "rtc"]

# the --chunking flag of `plug-vla serve` and `plug-vla predict` (eval takes chunking.KEY=VALUE)
CLI_HELP = (
    "how chunks are executed, ChunkExecution's fields as KEY=VALUE (repeatable): mode=replan|ensemble|rtc, "
    "execute=K (actions per chunk before predicting again; default: whole chunk for replan, 1 for "
    "ensemble, half for rtc), delay=N (replan/rtc: old actions that still run after a replan), "
    "ensemble_decay=M (ensemble weights exp(-M i), i = 0 for the OLDEST chunk, normalized), "
    "schedule=exp|linear|ones (rtc's inpainting weights); same keys as `plug-vla eval chunking.KEY=VALUE`"
)


def third_difference(actions: Tensor | np.ndarray) -> Tensor:
    """(..., T, D) -> (..., T - 3, D): x[t+3] - 3 x[t+2] + 3 x[t+1] - x[t]."""
    x = torch.as_tensor(actions, dtype=torch.float64)
    return x[..., 3:, :] - 3 * x[..., 2:-1, :] + 3 * x[..., 1:-2, :] - x[..., :-3, :]


def jerk(actions: Tensor | np.ndarray, dt: float = 1.0) -> float:
    """Mean squared third difference over time (divided by dt^6): lower is smoother."""
    d3 = third_difference(actions)
    return float(d3.pow(2).mean() / dt**6) if d3.numel() else 0.0


def jerk_report(trajectory: Tensor | np.ndarray, boundaries: list[int], dt: float = 1.0) -> dict[str, float]:
    """Jerk of an executed trajectory (B, T, D) split into windows that straddle a chunk boundary
    (a third difference over t..t+3 with t < b <= t+3) and windows inside one chunk."""
    d3 = third_difference(trajectory).pow(2) / dt**6  # (B, T-3, D)
    n = d3.shape[-2]
    at = torch.zeros(n, dtype=torch.bool)
    for b in boundaries:
        at[max(b - 3, 0) : min(b, n)] = True
    out = {"all": float(d3.mean()) if n else 0.0}
    out["boundary"] = float(d3[..., at, :].mean()) if bool(at.any()) else 0.0
    out["interior"] = float(d3[..., ~at, :].mean()) if bool((~at).any()) else 0.0
    return out


def ensemble_weights(n: int, decay: float) -> Tensor:
    """ACT's temporal-ensembling weights for n overlapping predictions, oldest first, summing to 1."""
    w = torch.exp(-decay * torch.arange(n, dtype=torch.float64))
    return w / w.sum()


def rtc_weights(horizon: int, overlap: int, delay: int = 0, schedule: Schedule = "exp") -> Tensor:
    """Inpainting weights (H,): 1 for the first ``delay`` steps, decaying over the rest of the
    ``overlap`` with the previous chunk, 0 after it (the RTC paper's soft mask)."""
    overlap = max(0, min(overlap, horizon))
    delay = max(0, min(delay, overlap))
    w = torch.zeros(horizon)
    w[:delay] = 1.0
    if schedule == "ones":
        w[:overlap] = 1.0
        return w
    i = torch.arange(delay, overlap, dtype=torch.float32)
    c = (overlap - i) / (overlap - delay + 1)
    if schedule == "exp":
        c = c * torch.expm1(c) / (math.e - 1.0)
    w[delay:overlap] = c
    return w


class ChunkExecutor:
    """Turns a chunk predictor into a per-step controller; records what it did for analysis.

    Call it once per control step with the current observation; it returns one action (B, D).
    ``trajectory()`` gives the executed actions (B, T, D), ``boundaries`` the steps where a new
    chunk's own actions start, ``overlaps`` per replan the previous chunk's unexecuted actions and
    the new chunk's actions for the same steps (how well consecutive chunks agree).
    """

    def __init__(
        self,
        predict: Predictor,
        horizon: int,
        execute: int,
        mode: Mode = "replan",
        *,
        delay: int = 0,
        ensemble_decay: float = 0.01,
        schedule: Schedule = "exp",
    ) -> None:
        if not 1 <= execute <= horizon:
            raise ValueError(f"execute must be in [1, horizon={horizon}], got {execute}")
        if execute + delay > horizon:
            raise ValueError(f"execute ({execute}) + delay ({delay}) exceeds the horizon ({horizon})")
        if mode not in ("replan", "ensemble", "rtc"):
            raise ValueError(f"chunk execution mode {mode!r} is not one of replan, ensemble, rtc")
        if mode == "ensemble" and delay:
            raise ValueError("delay applies to replan / rtc; ensemble predicts every `execute` steps")
        self.predict, self.horizon, self.execute, self.mode = predict, horizon, execute, mode
        self.delay, self.ensemble_decay, self.schedule = delay, ensemble_decay, schedule
        self.reset()

    def reset(self) -> None:
        self.t = 0
        self._chunk: Tensor | None = None
        self._pos = 0  # index of the next action in the current chunk
        self._active: list[tuple[int, Tensor]] = []  # ensemble: (start step, chunk)
        self.executed: list[Tensor] = []
        self.boundaries: list[int] = []
        self.overlaps: list[tuple[Tensor, Tensor]] = []

    def __call__(self, obs: Any) -> Tensor:
        a = self._ensemble(obs) if self.mode == "ensemble" else self._chunked(obs)
        self.executed.append(a)
        self.t += 1
        return a

    def _chunked(self, obs: Any) -> Tensor:
        if self._chunk is None:
            self._chunk = self.predict(obs, None, None)
            self._pos = 0
        elif self._pos >= self.execute:
            prev, k, h = self._chunk, self._pos, self.horizon
            left = prev[:, k:]
            prefix = weights = None
            if self.mode == "rtc":
                prefix = torch.zeros_like(prev)
                prefix[:, : h - k] = left
                weights = rtc_weights(h, h - k, self.delay, self.schedule).to(prev.device)
            new = self.predict(obs, prefix, weights).clone()
            self.overlaps.append((left.detach().cpu().clone(), new[:, : h - k].detach().cpu().clone()))
            if self.delay:  # these ran from the old chunk while the new one was computed
                new[:, : self.delay] = prev[:, k : k + self.delay]
            self._chunk, self._pos = new, 0
            self.boundaries.append(self.t + self.delay)
        a = self._chunk[:, self._pos]
        self._pos += 1
        return a

    def _ensemble(self, obs: Any) -> Tensor:
        if self.t % self.execute == 0:
            if self._active:
                self.boundaries.append(self.t)
            self._active.append((self.t, self.predict(obs, None, None)))
        self._active = [(s, c) for s, c in self._active if self.t - s < self.horizon]
        w = ensemble_weights(len(self._active), self.ensemble_decay)
        acts = torch.stack([c[:, self.t - s] for s, c in self._active])  # oldest first
        return (acts.double() * w.view(-1, 1, 1).to(acts.device)).sum(0).to(acts.dtype)

    def trajectory(self) -> Tensor:
        return torch.stack(self.executed, dim=1)

    def overlap_profile(self) -> Tensor:
        """Mean |previous chunk - new chunk| per step of their overlap (offset 0 = first new step)."""
        if not self.overlaps:
            return torch.zeros(0)
        return torch.stack([(a - b).abs().mean(dim=(0, 2)) for a, b in self.overlaps]).mean(0)

    def overlap_error(self, weights: Tensor | None = None) -> float:
        """Mean |previous chunk - new chunk| over their overlap, optionally weighted per step
        (e.g. by ``rtc_weights`` to ask "did the steps RTC was told to keep stay put?")."""
        prof = self.overlap_profile()
        if prof.numel() == 0:
            return 0.0
        if weights is None:
            return float(prof.mean())
        w = weights[: prof.numel()].to(prof.dtype)
        return float((prof * w).sum() / w.sum().clamp_min(1e-12))


@dataclass(frozen=True)
class ChunkExecution:
    """How a controller runs a head's chunks: one option that eval, the demo and predict read.

    mode: ``replan`` (run ``execute`` actions, predict again), ``ensemble`` (ACT: predict every
    ``execute`` steps, run the weighted mean of every chunk covering the step, weight
    ``exp(-ensemble_decay * i)`` with i = 0 for the OLDEST chunk, normalized to sum 1), ``rtc``
    (replan, the new chunk inpainted onto the old one's unexecuted actions, ``rtc_weights``).
    execute: actions per chunk before predicting again; None = the recipe's choice for the mode
    (whole chunk for replan, 1 for ensemble, half the chunk for rtc).
    delay: replan / rtc only: old-chunk actions that still run after a replan (inference latency).
    """

    mode: Mode = "replan"
    execute: int | None = None
    delay: int = 0
    ensemble_decay: float = 0.01
    schedule: Schedule = "exp"

    def __post_init__(self) -> None:
        if self.mode not in ("replan", "ensemble", "rtc"):
            raise ValueError(f"chunking.mode: {self.mode!r} is not one of replan, ensemble, rtc")
        if self.execute is not None and self.execute < 1:
            raise ValueError(
                f"chunking.execute: must be >= 1 (or null for the mode's default), got {self.execute}"
            )
        if self.delay < 0:
            raise ValueError(f"chunking.delay: must be >= 0, got {self.delay}")
        if self.mode == "ensemble" and self.delay:
            raise ValueError("chunking.delay applies to replan / rtc only; set chunking.delay=0 for ensemble")
        if self.ensemble_decay < 0:
            raise ValueError(
                f"chunking.ensemble_decay: must be >= 0 (0 = plain mean), got {self.ensemble_decay}"
            )

    @classmethod
    def from_options(
        cls, node: Mapping[str, Any] | None = None, replan_every: int | None = None, where: str = "chunking"
    ) -> ChunkExecution:
        """The typed option from a recipe's ``eval.chunking`` / the command line's ``chunking.*``
        mapping, plus the older ``replan_every`` (the ``execute`` of replan / rtc when the mapping
        names none; ensembling keeps its own default of a prediction every step)."""
        from plug_vla.core.config import ConfigError, bind

        try:
            return bind(cls, dict(node or {}), where=where).with_default_execute(replan_every)
        except ConfigError:
            raise
        except ValueError as e:
            raise ConfigError(str(e)) from None

    @classmethod
    def from_cli(cls, items: list[str] | None, flag: str = "--chunking") -> ChunkExecution | None:
        """``["mode=ensemble", "execute=2"]`` (a command's repeated ``--chunking``) -> the option;
        None when the flag was not given. Values are YAML scalars; a bad key or value names it."""
        if not items:
            return None
        from plug_vla.core.config import parse_key_values

        return cls.from_options(parse_key_values(items, flag, "chunking", "mode=ensemble"), None, where=flag)

    def with_default_execute(self, replan_every: int | None) -> ChunkExecution:
        """This option with ``execute`` taken from the older ``replan_every`` where it names none
        (replan / rtc; ensembling keeps its prediction every step)."""
        if self.execute is not None or not replan_every or self.mode == "ensemble":
            return self
        return replace(self, execute=int(replan_every))

    def steps(self, horizon: int) -> int:
        """Actions run per chunk for a head of this horizon (``execute`` or the mode's default)."""
        if self.execute is not None:
            k = self.execute
        elif self.mode == "ensemble":
            k = 1
        elif self.mode == "rtc":
            k = max(1, horizon // 2)
        else:
            k = horizon
        if not 1 <= k <= horizon or k + self.delay > horizon:
            raise ValueError(
                f"chunking: execute ({k}) + delay ({self.delay}) must fit the head's horizon ({horizon}); "
                f"lower chunking.execute or chunking.delay"
            )
        return k

    def executor(self, predict: Predictor, horizon: int) -> ChunkExecutor:
        return ChunkExecutor(
            predict,
            horizon,
            self.steps(horizon),
            self.mode,
            delay=self.delay,
            ensemble_decay=self.ensemble_decay,
            schedule=self.schedule,
        )

    def describe(self, horizon: int) -> str:
        """One line for the command's log."""
        k = self.steps(horizon)
        if self.mode == "ensemble":
            return (
                f"temporal ensembling: a chunk every {k} of {horizon} steps, weights exp(-{self.ensemble_decay} i), "
                f"i = 0 oldest"
            )
        extra = f", {self.delay} old actions run while predicting" if self.delay else ""
        what = "real-time chunking (inpainted)" if self.mode == "rtc" else "replanning"
        return f"{what} every {k} of the {horizon} actions of a chunk{extra}"
