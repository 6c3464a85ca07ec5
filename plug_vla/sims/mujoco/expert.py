"""Scripted expert for ``MujocoPickEnv``: reads the true cube pose and emits EEF targets.

Phases: travel above the named cube, descend, close, lift and hold. Heights and small offsets are
drawn from the episode seed, so recorded demonstrations vary while staying reproducible. Two ways
to emit targets: ``waypoints=True`` (what ``env.expert()`` records by default) commands each phase's
waypoint and lets the env's rate limit pace the arm, so every label names where the cube is;
``waypoints=False`` interpolates a smooth path at per-seed speeds. docs/EVAL.md has why.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from plug_vla.sims.mujoco.env import MujocoPickEnv


@dataclass
class ExpertStyle:
    """Per-episode randomness of the expert (all distances in metres, speeds in m per control step)."""

    travel_speed: float
    descend_speed: float
    lift_speed: float
    pregrasp_height: float  # above the cube centre
    grasp_offset: np.ndarray  # (dx, dy, dz) added to the cube centre for the grasp point
    close_steps: int
    lift_height: float  # target height of the grasp point at the end of the lift
    settle_tol: float  # how close the gripper must come to a waypoint before the next phase

    @classmethod
    def sample(cls, seed: int) -> ExpertStyle:
        rng = np.random.default_rng([int(seed), 1])  # a stream separate from the scene layout's
        return cls(
            travel_speed=float(rng.uniform(0.014, 0.020)),
            descend_speed=float(rng.uniform(0.009, 0.013)),
            lift_speed=float(rng.uniform(0.012, 0.018)),
            pregrasp_height=float(rng.uniform(0.08, 0.13)),
            grasp_offset=np.array(
                [rng.uniform(-0.006, 0.006), rng.uniform(-0.004, 0.004), rng.uniform(-0.002, 0.005)]
            ),
            close_steps=int(rng.integers(3, 6)),
            lift_height=float(rng.uniform(0.15, 0.20)),
            settle_tol=float(rng.uniform(0.006, 0.010)),
        )


CLOSED_FRACTION = 0.75  # finger opening below this fraction of fully open counts as closed
# Waypoint mode switches phase at fixed, generous radii: near a waypoint every recorded label already
# names the next one. (A tight, per-episode tolerance leaves frames at the waypoint still labelled
# with it; a regression policy there learns "stay", a fixed point it never leaves. Measured: a policy
# hovering at the pre-grasp point for the whole episode.)
TRAVEL_DONE = 0.03  # metres from the pre-grasp point
DESCEND_DONE = 0.012  # metres from the grasp point


class PickExpert:
    """Privileged pick policy: ``reset(env)`` after ``env.reset``, then ``act(env)`` every step.

    ``target`` picks another cube than the instruction names (tests of the success check, and a
    reference for the "other instruction" control); None follows the episode's task.
    """

    PHASES = ("travel", "descend", "close", "lift", "hold")

    def __init__(self, target: int | None = None, waypoints: bool = False, noise: float = 0.0) -> None:
        self.target = target
        self.waypoints = waypoints
        # DART-style noise injection (Laskey et al. 2017): ``perturb`` adds this much Gaussian noise
        # (metres, std) to the executed target while travelling (not while descending: there it
        # would keep the gripper from settling and record "wait" labels at the grasp point);
        # the recorded action stays the clean one, so the data shows how to recover from off-path
        # states instead of only the expert's own path.
        self.noise = noise
        self._rng = np.random.default_rng(0)
        self.style: ExpertStyle | None = None
        self.phase = "travel"
        self._cmd = np.zeros(3)
        self._wait = 0
        self._grasp_xy = np.zeros(2)

    def reset(self, env: MujocoPickEnv) -> None:
        self.style = ExpertStyle.sample(env.seed)
        self._rng = np.random.default_rng([int(env.seed), 2])
        self.phase = "travel"
        self._cmd = env.eef_pos()
        self._wait = 0

    def _approach(self, goal: np.ndarray, speed: float) -> float:
        """Move the commanded point toward ``goal`` by at most ``speed``; returns the remaining distance."""
        if self.waypoints:  # command the phase's waypoint itself; the env rate-limits the motion
            self._cmd = goal.copy()
            return 0.0
        delta = goal - self._cmd
        dist = float(np.linalg.norm(delta))
        self._cmd = goal.copy() if dist <= speed else self._cmd + delta * (speed / dist)
        return max(0.0, dist - speed)

    def act(self, env: MujocoPickEnv) -> np.ndarray:
        st = self.style
        if st is None:
            raise RuntimeError("PickExpert.act before reset(env)")
        cube = env.object_pos(env.target_index if self.target is None else self.target)
        eef = env.eef_pos()
        grip = 1.0
        if self.phase == "travel":
            goal = cube + st.grasp_offset
            goal[2] = cube[2] + st.pregrasp_height
            left = self._approach(goal, st.travel_speed)
            if left == 0.0 and np.linalg.norm(eef - goal) < (
                TRAVEL_DONE if self.waypoints else 2.0 * st.settle_tol
            ):
                self.phase = "descend"
        elif self.phase == "descend":
            goal = cube + st.grasp_offset
            left = self._approach(goal, st.descend_speed)
            if left == 0.0 and np.linalg.norm(eef - goal) < (
                DESCEND_DONE if self.waypoints else st.settle_tol
            ):
                self.phase, self._wait = "close", 0
        elif self.phase == "close":
            grip = -1.0
            self._wait += 1
            if self.waypoints:
                # lift once the fingers have closed on the cube: a rule the policy can read off the
                # finger opening in its state, where a step count since closing is not observable
                if self._wait > 1 and env.gripper_opening() < CLOSED_FRACTION * env.finger_open_width:
                    self.phase = "lift"
            elif self._wait >= st.close_steps:
                self.phase = "lift"
        if self.phase in ("lift", "hold"):
            grip = -1.0
            goal = self._cmd.copy()
            goal[2] = st.lift_height
            if self._approach(goal, st.lift_speed) == 0.0:
                self.phase = "hold"
        return np.array([*self._cmd, grip], dtype=np.float32)

    def perturb(self, action: np.ndarray) -> np.ndarray:
        """The action to execute for the recorded ``action`` (the same one when ``noise`` is 0)."""
        scale = self.noise if self.phase == "travel" else 0.0
        if scale <= 0.0:
            return action
        out = np.array(action, dtype=np.float32, copy=True)
        out[:3] += self._rng.normal(0.0, scale, 3).astype(np.float32)
        return out
