"""A deployment safety filter between the policy's decoded actions and the robot controller.

Policies are right most of the time and still emit outliers; the filter is the layer outside the
network that bounds what reaches the robot (GalaxeaVLA's deployment notes: joint limit, velocity
limit, workspace box). Rules, in order:

1. Non-finite commands (NaN / Inf) are rejected, never clamped (clamping NaN yields a limit value
   the policy never chose; lerobot's clamp even lets NaN through). The last safe command is held.
2. Command limits per dim (joint position limits, or bounds of a delta action) are clamped.
3. The change from the previous command is limited (velocity limit x control period), by scaling
   the whole step so its direction is kept.
4. EEF targets outside the workspace box: an EEF command is clamped into the box; a joint command
   whose forward kinematics (pinocchio) leaves the box is rejected (no joint-space clamp keeps the
   hand inside), and the last safe command is held.
5. Gripper dims are clamped to their range.
6. Watchdog: when no valid command arrived for ``watchdog_s``, ``tick`` holds the last command or
   stops; a command stamped older than ``watchdog_s`` is rejected as stale.

Every intervention is logged (python logging), recorded in ``interventions`` and counted.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

log = logging.getLogger(__name__)


class SafetyError(RuntimeError):
    """The filter cannot produce a safe command (nothing safe to hold yet)."""


@dataclass
class SafetyConfig:
    """Limits of one robot's command vector (absolute targets as the controller receives them)."""

    dim: int
    lower: list[float] | None = None  # per-dim command limits (clamped)
    upper: list[float] | None = None
    max_velocity: list[float] | float | None = None  # units/s per dim (joint rad/s, eef m/s)
    dt: float = 0.1  # control period: the step limit is max_velocity * dt
    velocity_dims: list[int] | None = None  # dims the velocity limit applies to (default: all but grippers)
    command: Literal["joint", "eef"] = "joint"
    eef_dims: list[int] = field(default_factory=lambda: [0, 1, 2])  # xyz inside an eef command
    joint_dims: list[int] | None = None  # joints inside a joint command fed to FK (default: first dof)
    workspace_low: list[float] | None = None  # xyz box for the end effector
    workspace_high: list[float] | None = None
    gripper_dims: list[int] = field(default_factory=list)
    gripper_range: tuple[float, float] = (-1.0, 1.0)
    watchdog_s: float | None = 0.5
    on_stale: Literal["hold", "stop"] = "hold"
    max_log: int = 10_000  # intervention records kept (counts are never truncated)


@dataclass(frozen=True)
class Intervention:
    kind: str  # nonfinite | limit | velocity | workspace | gripper | stale | watchdog
    time: float
    dims: tuple[int, ...]
    detail: str


@dataclass
class SafetyResult:
    """What to send: ``action`` (None only when stopping), and whether the input was used."""

    action: np.ndarray | None
    accepted: bool  # the policy's command went through (possibly clamped)
    interventions: list[Intervention]
    stop: bool = False

    @property
    def rejected(self) -> bool:
        return not self.accepted


class SafetyFilter:
    """Stateful filter: ``reset(current_command)`` once, then ``filter`` each command, ``tick`` each cycle.

    fk: ``q -> (pos (3,), rot)`` for joint commands checked against the workspace box, e.g.
    ``plug_vla.embodiments.kinematics.Kinematics.panda().fk``.
    """

    def __init__(
        self,
        config: SafetyConfig,
        fk: Callable[[np.ndarray], tuple[np.ndarray, Any]] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        c = config
        self.config, self.fk, self.clock = c, fk, clock
        self.lower = self._vec(c.lower, -np.inf, "lower")
        self.upper = self._vec(c.upper, np.inf, "upper")
        if (self.lower > self.upper).any():
            raise ValueError(f"safety: lower > upper in dims {np.where(self.lower > self.upper)[0].tolist()}")
        self.step = None
        if c.max_velocity is not None:
            self.step = self._vec(c.max_velocity, np.inf, "max_velocity") * c.dt
        vd = c.velocity_dims
        if vd is None:
            vd = [d for d in range(c.dim) if d not in c.gripper_dims]
        self.velocity_dims = np.asarray(vd, dtype=np.int64)
        self.box = None
        if c.workspace_low is not None or c.workspace_high is not None:
            if c.workspace_low is None or c.workspace_high is None or len(c.workspace_low) != 3:
                raise ValueError("safety: workspace_low and workspace_high need 3 values each")
            self.box = (np.asarray(c.workspace_low, float), np.asarray(c.workspace_high, float))
            if c.command == "joint" and fk is None:
                raise ValueError("safety: a workspace box on joint commands needs fk (forward kinematics)")
        self.last: np.ndarray | None = None
        self.last_time: float | None = None
        self._stale_noted = False  # the watchdog logs once per stale period, not every cycle
        self.interventions: list[Intervention] = []
        self.counts: Counter[str] = Counter()

    def _vec(self, v: Sequence[float] | float | None, default: float, name: str) -> np.ndarray:
        if v is None:
            return np.full(self.config.dim, default)
        a = (
            np.broadcast_to(np.asarray(v, dtype=np.float64), (self.config.dim,)).copy()
            if np.ndim(v) == 0
            else np.asarray(v, dtype=np.float64)
        )
        if a.shape != (self.config.dim,):
            raise ValueError(f"safety: {name} needs {self.config.dim} values, got {a.shape}")
        return a

    # -- state -------------------------------------------------------------------------------
    def reset(self, current: np.ndarray, now: float | None = None) -> None:
        """Start from the robot's current command (what is held until a valid command arrives)."""
        cur = np.asarray(current, dtype=np.float64)
        if cur.shape != (self.config.dim,) or not np.isfinite(cur).all():
            raise SafetyError(f"safety: reset needs a finite ({self.config.dim},) command, got {cur}")
        self.last, self.last_time = cur.copy(), self.clock() if now is None else now

    def _note(self, kind: str, now: float, dims: Sequence[int], detail: str, out: list[Intervention]) -> None:
        rec = Intervention(kind, now, tuple(int(d) for d in dims), detail)
        self.counts[kind] += 1
        if len(self.interventions) < self.config.max_log:
            self.interventions.append(rec)
        out.append(rec)
        log.warning("safety %s dims %s: %s", kind, list(rec.dims), detail)

    def _hold(self, now: float, notes: list[Intervention], stop: bool = False) -> SafetyResult:
        if stop:
            return SafetyResult(None, False, notes, stop=True)
        if self.last is None:
            raise SafetyError("safety: command rejected and no safe command to hold (call reset first)")
        return SafetyResult(self.last.copy(), False, notes)

    # -- filtering ---------------------------------------------------------------------------------
    def filter(
        self, action: np.ndarray, now: float | None = None, stamp: float | None = None
    ) -> SafetyResult:
        """One command -> what to send. ``stamp``: when the observation behind it was taken."""
        c = self.config
        now = self.clock() if now is None else now
        notes: list[Intervention] = []
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (c.dim,):
            raise SafetyError(f"safety: expected a ({c.dim},) command, got shape {np.shape(action)}")
        bad = np.where(~np.isfinite(a))[0]
        if bad.size:
            self._note("nonfinite", now, bad, f"rejected non-finite values {a[bad].tolist()}", notes)
            return self._hold(now, notes)
        if c.watchdog_s is not None and stamp is not None and now - stamp > c.watchdog_s:
            self._note("stale", now, (), f"command is {now - stamp:.3f} s old (> {c.watchdog_s} s)", notes)
            return self._hold(now, notes, stop=c.on_stale == "stop")
        out = a.copy()
        clipped = np.where((out < self.lower) | (out > self.upper))[0]
        if clipped.size:
            out = np.clip(out, self.lower, self.upper)
            msg = f"clamped {a[clipped].tolist()} to {out[clipped].tolist()}"
            self._note("limit", now, clipped, msg, notes)
        if self.step is not None and self.last is not None and self.velocity_dims.size:
            vd = self.velocity_dims
            delta = out[vd] - self.last[vd]
            ratio = np.abs(delta) / np.maximum(self.step[vd], 1e-12)
            if ratio.max() > 1.0:
                over = vd[ratio > 1.0]
                out[vd] = self.last[vd] + delta / ratio.max()
                msg = (
                    f"step {delta[ratio > 1.0].tolist()} exceeds {self.step[over].tolist()}; "
                    f"scaled by {1 / ratio.max():.3f}"
                )
                self._note("velocity", now, over, msg, notes)
        if self.box is not None:
            lo, hi = self.box
            if c.command == "eef":
                ed = np.asarray(c.eef_dims)
                p = out[ed]
                if ((p < lo) | (p > hi)).any():
                    out[ed] = np.clip(p, lo, hi)
                    self._note("workspace", now, ed, f"eef target {p.tolist()} clamped into the box", notes)
            else:
                assert self.fk is not None
                jd = c.joint_dims if c.joint_dims is not None else None
                q = out if jd is None else out[np.asarray(jd)]
                pos = np.asarray(self.fk(q)[0], dtype=np.float64).reshape(3)
                if ((pos < lo) | (pos > hi)).any():
                    msg = (
                        f"joint command puts the eef at {pos.round(4).tolist()}, outside "
                        f"[{lo.tolist()}, {hi.tolist()}]: rejected"
                    )
                    self._note("workspace", now, (), msg, notes)
                    return self._hold(now, notes)
        if c.gripper_dims:
            gd = np.asarray(c.gripper_dims)
            g = out[gd]
            lo_g, hi_g = c.gripper_range
            if ((g < lo_g) | (g > hi_g)).any():
                out[gd] = np.clip(g, lo_g, hi_g)
                self._note("gripper", now, gd, f"gripper {g.tolist()} clamped to [{lo_g}, {hi_g}]", notes)
        self.last, self.last_time, self._stale_noted = out.copy(), now, False
        return SafetyResult(out, True, notes)

    def filter_chunk(
        self, chunk: np.ndarray, now: float | None = None, stamp: float | None = None
    ) -> list[SafetyResult]:
        """(H, dim) actions, each limited relative to the previous one, as they will be executed."""
        now = self.clock() if now is None else now
        steps = np.asarray(chunk)
        return [self.filter(a, now=now + i * self.config.dt, stamp=stamp) for i, a in enumerate(steps)]

    def tick(self, now: float | None = None) -> SafetyResult | None:
        """Call every control cycle: None while commands are fresh, else the hold / stop command."""
        c = self.config
        now = self.clock() if now is None else now
        if c.watchdog_s is None or self.last_time is None or now - self.last_time <= c.watchdog_s:
            return None
        notes: list[Intervention] = []
        if not self._stale_noted:
            self._note(
                "watchdog",
                now,
                (),
                f"no valid command for {now - self.last_time:.3f} s (> {c.watchdog_s} s): {c.on_stale}",
                notes,
            )
            self._stale_noted = True
        return self._hold(now, notes, stop=c.on_stale == "stop")

    def summary(self) -> dict[str, int]:
        return dict(self.counts)
