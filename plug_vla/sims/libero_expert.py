"""Scripted pick-and-place expert for LIBERO tasks whose goal is one ``on`` / ``in`` predicate.

It reads privileged state (object poses and collision-geometry boxes from the MuJoCo sim) and drives
LIBERO's OSC delta-pose controller: hover above the grasp point (high enough to clear what stands
around it), descend, close, lift, carry the object over the target at a height that clears the
path, lower it until it rests at the release height, open, retreat. Bowls are pinched at the rim
on one of four sides, other objects across their narrow horizontal side; each candidate grasp is
scored by the gripper's clearance from the other objects at the grasp and at the placement, and
a grasp that stalls or closes on nothing moves on to the next candidate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

if TYPE_CHECKING:
    from plug_vla.sims.libero import LiberoEnv

POS_SCALE = 0.05  # metres per unit of the OSC position action (robosuite's output_max)
ROT_SCALE = 0.5  # radians per unit of the OSC rotation action
OPEN, CLOSE = -1.0, 1.0
BOWLS = ("bowl",)
GRIPPER_HALF_SPAN = 0.06  # half the open fingers' extent along their closing axis (m)
GRIPPER_HALF_DEPTH = 0.03  # half the hand's extent across it
FINGER_REACH = 0.015  # fingertips below the eef point
RIM_INSET = 0.012  # grasp this far inside a bowl's outer radius (on the wall)
RIM_DEPTH = 0.018  # fingertip centre this far below the rim
CLEARANCE_ENOUGH = 0.03  # beyond this clearance, candidates keep their preferred order
HOVER_MARGIN = 0.03  # fingertips this far above anything around the grasp while hovering
MAX_EEF_Z = 1.30  # highest carry height the arm reaches comfortably (world z; table top at 0.90)
EMPTY_GRIP = 0.004  # finger qpos below this after closing: nothing between the fingers
STALL_STEPS = 12  # steps without progress before a grasp attempt is given up
CLOSE_ENOUGH = 0.015  # a descent stalled this close to the grasp point closes there
QUARTER_TURN = 1.2  # |yaw| beyond this (rad): pick the sign by the wrist joint's room


def _axis_angle(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix -> axis-angle vector (angle in [0, pi])."""
    cos = np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    n = float(np.linalg.norm(axis))
    if n < 1e-9:  # angle near pi: the axis from the symmetric part
        w, v = np.linalg.eigh((rot + rot.T) / 2.0)
        return v[:, int(np.argmax(w))] * angle
    return axis / n * angle


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _quat_xyzw_to_mat(q: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.array([q[3], q[0], q[1], q[2]], dtype=np.float64))
    return m.reshape(3, 3)


def subtree_geoms(model: mujoco.MjModel, body: int) -> np.ndarray:
    """Collision geoms of ``body`` and every body below it."""
    inside = np.zeros(model.nbody, dtype=bool)
    inside[body] = True
    for b in range(body + 1, model.nbody):  # MuJoCo numbers children after their parents
        inside[b] = inside[model.body_parentid[b]]
    return np.flatnonzero(
        inside[model.geom_bodyid] & ((model.geom_contype != 0) | (model.geom_conaffinity != 0))
    )


_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)


def _geom_corners(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> np.ndarray:
    """World corners (G*8, 3) of the geoms' own boxes (``geom_aabb``), posed by the sim."""
    aabb = model.geom_aabb[geoms]  # (G, 6): local centre, half sizes
    pts = aabb[:, None, :3] + aabb[:, None, 3:] * _CORNERS[None]
    mats = data.geom_xmat[geoms].reshape(-1, 3, 3)
    return (np.einsum("gij,gkj->gki", mats, pts) + data.geom_xpos[geoms][:, None]).reshape(-1, 3)


def geoms_aabb(
    model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World axis-aligned box around the geoms."""
    pts = _geom_corners(model, data, geoms)
    return pts.min(0), pts.max(0)


Box = tuple[np.ndarray, np.ndarray]


def _clearance(box: Box, others: list[Box]) -> float:
    """Smallest gap between ``box`` and any of ``others`` (negative: the shallowest-axis overlap)."""
    lo, hi = box
    best = np.inf
    for olo, ohi in others:
        best = min(best, float(np.maximum(olo - hi, lo - ohi).max()))
    return best


def _segment_box_distance(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, n: int = 16) -> float:
    """Approximate xy distance from segment a-b to a 2-D box (sampled along the segment)."""
    pts = a[None] + np.linspace(0.0, 1.0, n)[:, None] * (b - a)[None]
    d = np.maximum(np.maximum(lo[None] - pts, pts - hi[None]), 0.0)
    return float(np.linalg.norm(d, axis=1).min())


@dataclass
class Grasp:
    point: np.ndarray  # eef position at the grasp (world)
    yaw: float  # gripper yaw relative to its start orientation
    score: float


class LiberoPickPlaceExpert:
    """Privileged pick-and-place for one ``on(obj, target)`` / ``in(obj, target)`` goal.

    ``reset(env)`` after ``env.reset``; ``act(env)`` once per step returns a 7-D action.
    """

    def __init__(
        self,
        hover_height: float = 0.08,
        carry_clearance: float = 0.05,
        release_height: float = 0.015,
        close_steps: int = 12,
        open_steps: int = 8,
    ) -> None:
        self.hover_height = hover_height
        self.carry_clearance = carry_clearance
        self.release_height = release_height
        self.close_steps = close_steps
        self.open_steps = open_steps
        self.phase = "hover"

    @staticmethod
    def supports(env: LiberoEnv) -> bool:
        goal = env.goal
        return len(goal) == 1 and len(goal[0]) == 3 and goal[0][0] in ("on", "in")

    # -- scene -----------------------------------------------------------------------------------
    def _model_data(self, env: LiberoEnv) -> tuple[mujoco.MjModel, mujoco.MjData]:
        sim = env.robosuite_env.sim
        return sim.model._model, sim.data._data

    def _aabb(self, env: LiberoEnv, geoms: np.ndarray) -> Box:
        return geoms_aabb(*self._model_data(env), geoms)

    def _eef(self, env: LiberoEnv) -> tuple[np.ndarray, np.ndarray]:
        r = env.raw_obs
        return np.asarray(r["robot0_eef_pos"], dtype=np.float64), _quat_xyzw_to_mat(r["robot0_eef_quat"])

    def _obj_pos(self, env: LiberoEnv) -> np.ndarray:
        return self._model_data(env)[1].xpos[self._obj_body].copy()

    def _boxes(self, env: LiberoEnv, skip_parent: bool = False) -> list[Box]:
        """Boxes of everything except the held object (and an object target / the site's parent)."""
        return [self._aabb(env, g) for name, g in self._others if not (skip_parent and name == self._parent)]

    def _target_frame(self, env: LiberoEnv) -> tuple[np.ndarray, float]:
        """Where the object's centre goes (xy) and the height its bottom is released above."""
        _, data = self._model_data(env)
        if self._target_site is not None:
            pos = data.site_xpos[self._target_site].copy()
            if self._target_geoms is not None and len(self._target_geoms):
                return pos, max(float(pos[2]), self._surface_under(env, pos[:2]))
            return pos, float(pos[2])
        lo, hi = self._aabb(env, self._target_geoms)
        pos = data.xpos[self._target_body]
        return np.array([pos[0], pos[1], (lo[2] + hi[2]) / 2.0]), float(hi[2])

    def _surface_under(self, env: LiberoEnv, xy: np.ndarray) -> float:
        """Highest top among the target's geoms whose boxes cover ``xy`` (what a site region lies on)."""
        model, data = self._model_data(env)
        pts = _geom_corners(model, data, self._target_geoms).reshape(-1, 8, 3)
        lo, hi = pts.min(1), pts.max(1)
        cover = (lo[:, 0] <= xy[0]) & (xy[0] <= hi[:, 0]) & (lo[:, 1] <= xy[1]) & (xy[1] <= hi[:, 1])
        return float(hi[cover, 2].max()) if cover.any() else -np.inf

    # -- episode ---------------------------------------------------------------------------------
    def reset(self, env: LiberoEnv) -> None:
        if not self.supports(env):
            raise ValueError(
                f"LiberoPickPlaceExpert handles one on/in goal, not {env.goal} ({env.instruction!r})"
            )
        rs = env.robosuite_env
        model, _ = self._model_data(env)
        pred, obj, target = env.goal[0]
        self.pred, self.obj_name, self.target_name = pred, obj, target
        self._obj_body = int(rs.obj_body_id[obj])
        self._obj_geoms = subtree_geoms(model, self._obj_body)
        self._target_site: int | None = None
        self._target_body: int | None = None
        self._target_geoms: np.ndarray | None = None
        self._parent: str | None = None
        if target in rs.object_sites_dict:
            self._target_site = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, target))
            self._parent = rs.object_states_dict[target].parent_name
            if self._parent in rs.obj_body_id:
                self._target_geoms = subtree_geoms(model, int(rs.obj_body_id[self._parent]))
        else:
            self._target_body = int(rs.obj_body_id[target])
            self._target_geoms = subtree_geoms(model, self._target_body)
        skip = {obj} | ({target} if self._target_body is not None else set())
        names = [n for n in (*rs.objects_dict, *rs.fixtures_dict) if n not in skip and n in rs.obj_body_id]
        others = [(n, subtree_geoms(model, int(rs.obj_body_id[n]))) for n in names]
        self._others = [(n, g) for n, g in others if len(g)]
        self.kind = "bowl" if any(b in obj for b in BOWLS) else "box"
        self._rot0 = self._eef(env)[1]
        self._q7 = float(env.raw_obs["robot0_joint_pos"][6])
        self._cands = self._plan_grasps(env)
        self._next_grasp(env)

    def _gripper_box(self, eef: np.ndarray, yaw: float, top: float | None = None) -> Box:
        """A box around the open fingers and the hand at ``eef`` with ``yaw`` (up to ``top``)."""
        along = _rot_z(yaw) @ self._rot0[:, 1]  # the finger closing axis in the world
        half = np.abs(along[:2]) * GRIPPER_HALF_SPAN + np.abs(along[1::-1]) * GRIPPER_HALF_DEPTH
        lo = np.array([eef[0] - half[0], eef[1] - half[1], eef[2] - FINGER_REACH])
        hi = np.array([eef[0] + half[0], eef[1] + half[1], max(eef[2] + 0.10, top or -np.inf)])
        return lo, hi

    def _object_frame(self, env: LiberoEnv) -> tuple[np.ndarray, np.ndarray, float]:
        """Centre, horizontal half extents along the object's own axes, and the yaw of its x axis."""
        model, data = self._model_data(env)
        rot = data.xmat[self._obj_body].reshape(3, 3)
        yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
        axes = _rot_z(yaw)[:, :2]  # the body's x / y projected onto the table
        pts = _geom_corners(model, data, self._obj_geoms)
        c = (pts.min(0) + pts.max(0)) / 2.0
        local = (pts[:, :2] - c[:2]) @ axes[:2]
        return c, np.abs(local).max(0), yaw

    def _yaw_for(self, axis_angle: float) -> float:
        """Gripper yaw (relative to its start) that makes the fingers close along world ``axis_angle``.

        The fingers are symmetric, so yaw and yaw +- pi grasp alike; near a quarter turn the sign
        that turns the last wrist joint back toward the middle of its range wins (measured: a
        negative yaw raises q7, which starts near 0.8 of its +-2.9 rad range).
        """
        fingers = float(np.arctan2(self._rot0[1, 1], self._rot0[0, 1]))
        yaw = float((axis_angle - fingers + np.pi / 2.0) % np.pi - np.pi / 2.0)
        if abs(yaw) > QUARTER_TURN and np.sign(yaw) != np.sign(self._q7 or 1.0):
            yaw -= float(np.sign(yaw)) * np.pi
        return yaw

    def _plan_grasps(self, env: LiberoEnv) -> list[Grasp]:
        """Candidate grasps, best first: clearance at the grasp and at the placement, then preference."""
        lo, hi = self._aabb(env, self._obj_geoms)
        self._obj_lo_z = float(lo[2])
        cands: list[tuple[np.ndarray, float]] = []
        if self.kind == "bowl":
            centre = (lo + hi) / 2.0
            radius = (hi[0] - lo[0] + hi[1] - lo[1]) / 4.0 - RIM_INSET
            for ang in (np.pi, 0.0, np.pi / 2.0, -np.pi / 2.0):  # -x (robot side) first, then +x, +-y
                off = radius * np.array([np.cos(ang), np.sin(ang), 0.0])
                cands.append(
                    (centre + off + np.array([0.0, 0.0, hi[2] - RIM_DEPTH - centre[2]]), self._yaw_for(ang))
                )
        else:
            centre, half, yaw = self._object_frame(env)
            z = max(lo[2] + 0.6 * (hi[2] - lo[2]), hi[2] - 0.03)  # tall things: near the top
            narrow = yaw if half[0] <= half[1] else yaw + np.pi / 2.0  # close across the narrow side
            cands.append((np.array([centre[0], centre[1], z]), self._yaw_for(narrow)))
        boxes, place_boxes = self._boxes(env), self._boxes(env, skip_parent=True)
        target, surface = self._target_frame(env)
        centre = (lo + hi) / 2.0
        out = []
        for k, (point, yaw) in enumerate(cands):
            point[2] = max(point[2], lo[2] + 0.012)
            place = np.array(
                [
                    target[0] + point[0] - centre[0],
                    target[1] + point[1] - centre[1],
                    surface + self.release_height + point[2] - lo[2],
                ]
            )
            score = min(
                _clearance(self._gripper_box(point, yaw), boxes),
                _clearance(self._gripper_box(place, yaw), place_boxes),
            )
            out.append(Grasp(point, yaw, min(score, CLEARANCE_ENOUGH) - 1e-3 * k))
        return sorted(out, key=lambda g: -g.score)

    def _next_grasp(self, env: LiberoEnv) -> None:
        """Take the best remaining candidate (the last one is kept for retries)."""
        g = self._cands.pop(0) if len(self._cands) > 1 else self._cands[0]
        self.grasp, self.yaw = g.point.copy(), g.yaw
        near = [
            b
            for b in self._boxes(env)
            if _clearance(self._gripper_box(self.grasp, self.yaw, top=MAX_EEF_Z), [b]) < 0.02
        ]
        top = max([float(b[1][2]) for b in near], default=-np.inf)
        self._hover_z = min(
            max(self.grasp[2] + self.hover_height, top + HOVER_MARGIN + FINGER_REACH), MAX_EEF_Z
        )
        self.phase, self._count, self._best = "hover", 0, np.inf

    def _carry_height(self, env: LiberoEnv, start: np.ndarray, end: np.ndarray, surface: float) -> float:
        """Lowest safe height for the object's bottom over the straight path from start to end."""
        lo, hi = self._aabb(env, self._obj_geoms)
        reach = max(hi[0] - lo[0], hi[1] - lo[1]) / 2.0 + 0.03
        top = max(surface, self._obj_lo_z)
        for olo, ohi in self._boxes(env):
            if _segment_box_distance(start[:2], end[:2], olo[:2], ohi[:2]) < reach:
                top = max(top, float(ohi[2]))
        return top + self.carry_clearance

    # -- control ---------------------------------------------------------------------------------
    def _move(self, env: LiberoEnv, goal: np.ndarray, speed: float, grip: float) -> tuple[np.ndarray, float]:
        eef, rot = self._eef(env)
        v = (goal - eef) / POS_SCALE
        n = float(np.linalg.norm(v))
        if n > speed:
            v *= speed / n
        w = np.clip(_axis_angle(_rot_z(self.yaw) @ self._rot0 @ rot.T) / ROT_SCALE, -1.0, 1.0)
        return np.concatenate([v, w, [grip]]).astype(np.float32), float(np.linalg.norm(goal - eef))

    def _stalled(self, d: float) -> bool:
        """No progress toward the current waypoint for STALL_STEPS steps."""
        if d < self._best - 1e-3:
            self._best, self._count = d, 0
        else:
            self._count += 1
        return self._count >= STALL_STEPS

    def _retry(self, env: LiberoEnv) -> np.ndarray:
        """Give up this grasp: open, go back up, and start over with the next candidate."""
        self._next_grasp(env)
        self.phase = "rise"
        return self.act(env)

    def act(self, env: LiberoEnv) -> np.ndarray:
        eef, _ = self._eef(env)
        hover = np.array([self.grasp[0], self.grasp[1], self._hover_z])
        if self.phase == "rise":  # straight up to the hover height before travelling
            a, d = self._move(env, np.array([eef[0], eef[1], max(eef[2], self._hover_z)]), 1.0, OPEN)
            if d < 0.01:
                self.phase, self._best, self._count = "hover", np.inf, 0
            return a
        if self.phase == "hover":
            a, d = self._move(env, hover, 1.0, OPEN)
            if d < 0.01:
                self.phase, self._best, self._count = "descend", np.inf, 0
            elif self._stalled(d):
                return self._retry(env)
            return a
        if self.phase == "descend":
            a, d = self._move(env, self.grasp, 0.5, OPEN)
            stalled = self._stalled(d)
            if d < 0.006 or (stalled and d < CLOSE_ENOUGH):  # stalled close by: a finger on the rim
                self.phase, self._count = "close", 0
            elif stalled:
                return self._retry(env)
            return a
        if self.phase == "close":
            a, _ = self._move(env, self.grasp, 0.3, CLOSE)
            self._count += 1
            if self._count >= self.close_steps:
                if float(np.abs(env.raw_obs["robot0_gripper_qpos"]).sum()) < EMPTY_GRIP:
                    return self._retry(env)  # closed on nothing
                self._start_carry(env)
                self.phase = "lift"
            return a
        if self.phase == "lift":
            a, d = self._move(env, np.array([eef[0], eef[1], self._carry_z]), 0.8, CLOSE)
            if self._obj_pos(env)[2] < self._lift_start_obj_z + (eef[2] - self._lift_start_eef_z) - 0.03:
                return self._retry(env)  # the object stayed behind: slipped out
            if d < 0.02:
                self.phase = "carry"
            return a
        target, surface = self._target_frame(env)
        # steer the object, not the hand: the grasp may slip a little while carrying
        place_xy = eef[:2] + target[:2] - self._obj_pos(env)[:2]
        if self.phase == "carry":
            a, d = self._move(env, np.array([place_xy[0], place_xy[1], self._carry_z]), 1.0, CLOSE)
            if d < 0.01:
                self.phase, self._best, self._count = "lower", np.inf, 0
            return a
        if self.phase == "lower":
            lo, _ = self._aabb(env, self._obj_geoms)
            release_z = eef[2] + surface + self.release_height - lo[2]
            a, d = self._move(env, np.array([place_xy[0], place_xy[1], release_z]), 0.4, CLOSE)
            if d < 0.006 or self._stalled(d):  # resting on something a little high: let go there
                self.phase, self._count = "release", 0
            return a
        if self.phase == "release":
            a, _ = self._move(env, eef, 0.2, OPEN)
            self._count += 1
            if self._count >= self.open_steps:
                self.phase = "retreat"
            return a
        a, _ = self._move(env, np.array([eef[0], eef[1], self._carry_z + 0.05]), 0.5, OPEN)
        return a

    def _start_carry(self, env: LiberoEnv) -> None:
        """After closing: a carry height that clears the straight path to the target."""
        eef, _ = self._eef(env)
        obj = self._obj_pos(env)
        lo, _ = self._aabb(env, self._obj_geoms)
        bottom_below_eef = float(eef[2] - lo[2])
        target, surface = self._target_frame(env)
        bottom = self._carry_height(env, obj[:2], target[:2], surface)
        self._carry_z = min(max(bottom + bottom_below_eef, eef[2] + 0.03), MAX_EEF_Z)
        self._lift_start_obj_z, self._lift_start_eef_z = float(obj[2]), float(eef[2])
