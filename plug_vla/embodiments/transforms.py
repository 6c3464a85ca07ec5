"""Normalization and rotation transforms, each with its exact inverse.

One definition serves training (dataset -> model) and inference (model -> robot), so the two can
never drift apart: the #1 cause of silent 0% success in peers' issue trackers.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

import numpy as np
import torch
from torch import Tensor

NormMode = Literal[
    "mean_std",
    "min_max",
    "q01_q99",
    "fixed",
    "identity",
    "q01_q99_galaxea",
    "min_max_galaxea",
    "fixed_galaxea",
    "min_max_starvla",
]
EPS = 1e-8
NEEDS: dict[str, tuple[str, ...]] = {
    "mean_std": ("mean", "std"),
    "min_max": ("min", "max"),
    "q01_q99": ("q01", "q99"),
    "fixed": (),
    "identity": (),
    "q01_q99_galaxea": ("q01", "q99"),
    "min_max_galaxea": ("min", "max"),
    "fixed_galaxea": (),
    "min_max_starvla": ("min", "max"),
}
# GalaxeaVLA's LinearNormalizer (galaxea_fm/utils/normalizer.py at 55d09c8): ranges below this are
# "ignored": scale 1 and offset -lo (the value minus its constant), not an error
GALAXEA_RANGE_TOL = 1e-4
GALAXEA_MODES = ("q01_q99_galaxea", "min_max_galaxea", "fixed_galaxea")


class StatsError(ValueError):
    """Normalization statistics that would silently break a policy (NaN, zero variance, missing)."""


def _as_np(v: object) -> np.ndarray:
    """1-D per-dim stats, or 2-D (H, D) per-chunk-step stats (stepwise action normalization)."""
    a = np.asarray(v, dtype=np.float64)
    return a.reshape(-1) if a.ndim != 2 else a


def check_stats(key: str, stats: Mapping[str, object], mode: NormMode, dim: int) -> dict[str, np.ndarray]:
    """Validate the stats one key needs for ``mode``; returns them as float arrays ((D,) or (H, D))."""
    need = NEEDS[mode]
    out: dict[str, np.ndarray] = {}
    for n in need:
        if n not in stats:
            raise StatsError(f"stats for {key!r}: {mode} normalization needs {n!r}; have {sorted(stats)}")
        a = _as_np(stats[n])
        if a.shape[-1] != dim:
            raise StatsError(f"stats for {key!r}.{n}: expected {dim} values, got {a.shape[-1]}")
        if not np.isfinite(a).all():
            raise StatsError(f"stats for {key!r}.{n} contain NaN or Inf: {a.tolist()}")
        out[n] = a
    if mode == "mean_std" and (out["std"] <= 0).any():
        bad = sorted(set(np.where(out["std"] <= 0)[-1].tolist()))
        raise StatsError(f"stats for {key!r}: zero variance in dims {bad} (std {out['std'].tolist()})")
    lo_hi = {"min_max": ("min", "max"), "q01_q99": ("q01", "q99")}.get(mode)  # galaxea modes: tolerated
    if lo_hi and (out[lo_hi[1]] - out[lo_hi[0]] <= 0).any():
        bad = sorted(set(np.where(out[lo_hi[1]] - out[lo_hi[0]] <= 0)[-1].tolist()))
        raise StatsError(f"stats for {key!r}: zero range in dims {bad} ({lo_hi[0]}..{lo_hi[1]})")
    return out


class Normalizer:
    """Affine normalization of one vector key: x_norm = (x - shift) / scale, with per-dim exceptions.

    ``skip_dims`` are passed through unchanged (e.g. a gripper already in {-1, 1}).
    min_max, q01_q99 and fixed map to [-1, 1]; nothing is clipped, so the inverse is exact.
    ``fixed`` uses a constant range instead of data stats (GalaxeaVLA's "0/100" gripper exception:
    a gripper whose dataset range is degenerate still maps its physical range onto [-1, 1]).
    Stats of shape (H, D) normalize each chunk step separately (stepwise action normalization).

    ``*_galaxea`` modes are GalaxeaVLA's ``SingleFieldLinearNormalizer`` as it computes it (G0Tiny's
    checkpoints were trained with it): ``x * scale + offset`` with ``scale = 2 / (hi - lo)`` and
    ``offset = -1 - scale * lo`` in float32, and a dim whose range is below 1e-4 gets scale 1 and
    offset ``-lo`` instead of an error; the inverse is ``(x - offset) / scale``.

    ``min_max_starvla`` is StarVLA's ``min_max`` Normalizer (its LIBERO actions) in its own order of
    float32 operations: ``2 * ((x - min) / (max - min)) - 1``, 0 where min == max (then the inverse
    ``(x + 1) / 2 * (max - min) + min`` gives min back), nothing clipped.
    """

    def __init__(
        self,
        key: str,
        mode: NormMode,
        stats: Mapping[str, object] | None,
        dim: int,
        skip_dims: tuple[int, ...] = (),
        fixed_range: tuple[float, float] | None = None,
    ) -> None:
        self.key, self.mode, self.dim = key, mode, dim
        shift, scale = np.zeros(dim), np.ones(dim)
        self.galaxea = mode in GALAXEA_MODES
        self.starvla = mode == "min_max_starvla"
        if self.starvla:
            if stats is None:
                raise StatsError(f"no normalization stats for {key!r} ({mode})")
            st = check_stats(key, stats, mode, dim)
            lo = torch.as_tensor(st["min"], dtype=torch.float32)
            hi = torch.as_tensor(st["max"], dtype=torch.float32)
            self.keep = torch.zeros(lo.shape[-1], dtype=torch.bool)  # skipped dims pass through
            for d in skip_dims:
                self.keep[d] = True
            self.stepwise = lo.ndim == 2
            self.shift, self.scale = lo, hi - lo  # min and the range, for _params' chunk slicing
            return
        if self.galaxea:
            self._init_galaxea(mode, stats, dim, skip_dims, fixed_range)
            return
        if mode == "fixed":
            if fixed_range is None or len(fixed_range) != 2 or not fixed_range[1] > fixed_range[0]:
                raise StatsError(
                    f"{key!r}: fixed normalization needs fixed_range=(lo, hi) with hi > lo, got {fixed_range}"
                )
            lo, hi = float(fixed_range[0]), float(fixed_range[1])
            shift, scale = np.full(dim, (hi + lo) / 2.0), np.full(dim, (hi - lo) / 2.0)
        elif mode != "identity":
            if stats is None:
                raise StatsError(f"no normalization stats for {key!r} ({mode})")
            s = check_stats(key, stats, mode, dim)
            if mode == "mean_std":
                shift, scale = s["mean"], s["std"]
            else:
                lo, hi = (s["min"], s["max"]) if mode == "min_max" else (s["q01"], s["q99"])
                shift, scale = (hi + lo) / 2.0, (hi - lo) / 2.0
        shift, scale = np.array(shift, dtype=np.float64), np.array(scale, dtype=np.float64)
        for d in skip_dims:
            shift[..., d], scale[..., d] = 0.0, 1.0
        self.stepwise = shift.ndim == 2
        self.shift = torch.as_tensor(shift, dtype=torch.float32)
        self.scale = torch.as_tensor(np.maximum(scale, EPS), dtype=torch.float32)

    def _init_galaxea(
        self,
        mode: NormMode,
        stats: Mapping[str, object] | None,
        dim: int,
        skip_dims: tuple[int, ...],
        fixed_range: tuple[float, float] | None,
    ) -> None:
        if mode == "fixed_galaxea":
            if fixed_range is None or len(fixed_range) != 2:
                raise StatsError(f"{self.key!r}: fixed_galaxea normalization needs fixed_range=(lo, hi)")
            lo = torch.full((dim,), float(fixed_range[0]), dtype=torch.float32)
            hi = torch.full((dim,), float(fixed_range[1]), dtype=torch.float32)
        else:
            if stats is None:
                raise StatsError(f"no normalization stats for {self.key!r} ({mode})")
            s = check_stats(self.key, stats, mode, dim)
            names = ("q01", "q99") if mode == "q01_q99_galaxea" else ("min", "max")
            lo = torch.as_tensor(s[names[0]], dtype=torch.float32)
            hi = torch.as_tensor(s[names[1]], dtype=torch.float32)
        rng = hi - lo
        ignore = rng < GALAXEA_RANGE_TOL
        rng = torch.where(ignore, torch.full_like(rng, 2.0), rng)
        mul = 2.0 / rng
        add = -1.0 - mul * lo
        add = torch.where(ignore, 0.0 - lo, add)
        for d in skip_dims:
            mul[..., d], add[..., d] = 1.0, 0.0
        # stored as shift/scale of the other modes' form is not exact in float32: keep GalaxeaVLA's own
        self.mul, self.add = mul, add
        self.stepwise = mul.ndim == 2
        self.shift, self.scale = add, mul

    def _params(self, x: Tensor) -> tuple[Tensor, Tensor]:
        shift, scale = self.shift.to(x.device, x.dtype), self.scale.to(x.device, x.dtype)
        if self.stepwise:
            h = x.shape[-2] if x.ndim >= 2 else 0
            if x.ndim < 3 or h > shift.shape[0]:
                raise StatsError(
                    f"{self.key!r}: stepwise stats cover {shift.shape[0]} chunk steps; got a tensor of shape "
                    f"{tuple(x.shape)} (need (B, H<={shift.shape[0]}, {self.dim}))"
                )
            shift, scale = shift[:h], scale[:h]
        return shift, scale

    def __call__(self, x: Tensor) -> Tensor:
        shift, scale = self._params(x)
        if self.galaxea:  # shift/scale hold GalaxeaVLA's offset/scale
            return x * scale + shift
        if self.starvla:  # shift/scale hold min and max - min
            flat = scale == 0
            n = 2 * ((x - shift) / torch.where(flat, torch.ones_like(scale), scale)) - 1
            n = torch.where(flat, torch.zeros_like(n), n)
            return torch.where(self.keep.to(x.device), x, n)
        return (x - shift) / scale

    def inverse(self, x: Tensor) -> Tensor:
        shift, scale = self._params(x)
        if self.galaxea:
            return (x - shift) / scale
        if self.starvla:
            return torch.where(self.keep.to(x.device), x, (x + 1) / 2 * scale + shift)
        return x * scale + shift


# --- rotations (all batched over leading dims, float tensors) --------------------------------


def quat_to_matrix(q: Tensor, order: Literal["xyzw", "wxyz"] = "xyzw") -> Tensor:
    if order == "wxyz":
        w, x, y, z = q.unbind(-1)
    else:
        x, y, z, w = q.unbind(-1)
    n = torch.sqrt(w * w + x * x + y * y + z * z).clamp_min(EPS)
    w, x, y, z = w / n, x / n, y / n, z / n
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(m: Tensor, order: Literal["xyzw", "wxyz"] = "xyzw") -> Tensor:
    """Rotation matrix -> unit quaternion with w >= 0 (numerically stable branch selection)."""
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    m01, m02, m10 = m[..., 0, 1], m[..., 0, 2], m[..., 1, 0]
    m12, m20, m21 = m[..., 1, 2], m[..., 2, 0], m[..., 2, 1]
    cand = torch.stack(
        [
            torch.stack([1 + tr, m21 - m12, m02 - m20, m10 - m01], -1),
            torch.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
            torch.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
            torch.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
        ],
        dim=-2,
    )  # (..., 4, 4) rows: candidate (w, x, y, z) * 4 * component
    diag = torch.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    idx = diag.argmax(-1, keepdim=True)
    q = torch.gather(cand, -2, idx.unsqueeze(-1).expand(*idx.shape[:-1], 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(EPS)
    q = torch.where(q[..., :1] < 0, -q, q)
    w, x, y, z = q.unbind(-1)
    return torch.stack([w, x, y, z] if order == "wxyz" else [x, y, z, w], -1)


def axis_angle_to_matrix(v: Tensor) -> Tensor:
    theta = v.norm(dim=-1, keepdim=True)
    half = theta / 2
    small = theta < 1e-8
    k = torch.where(small, 0.5 - theta * theta / 48, torch.sin(half) / theta.clamp_min(1e-12))
    q = torch.cat([v * k, torch.cos(half)], -1)  # xyzw
    return quat_to_matrix(q, "xyzw")


def matrix_to_axis_angle(m: Tensor) -> Tensor:
    q = matrix_to_quat(m, "xyzw")
    xyz, w = q[..., :3], q[..., 3:]
    s = xyz.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, w)
    k = torch.where(s < 1e-8, 2.0 + angle * 0, angle / s.clamp_min(1e-12))
    return xyz * k


def euler_xyz_to_matrix(e: Tensor) -> Tensor:
    """Extrinsic x-y-z (roll, pitch, yaw): R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    r, p, y = e.unbind(-1)
    cr, sr, cp, sp, cy, sy = r.cos(), r.sin(), p.cos(), p.sin(), y.cos(), y.sin()
    return torch.stack(
        [
            cy * cp,
            cy * sp * sr - sy * cr,
            cy * sp * cr + sy * sr,
            sy * cp,
            sy * sp * sr + cy * cr,
            sy * sp * cr - cy * sr,
            -sp,
            cp * sr,
            cp * cr,
        ],
        -1,
    ).reshape(*e.shape[:-1], 3, 3)


def matrix_to_euler_xyz(m: Tensor) -> Tensor:
    pitch = torch.asin((-m[..., 2, 0]).clamp(-1.0, 1.0))
    roll = torch.atan2(m[..., 2, 1], m[..., 2, 2])
    yaw = torch.atan2(m[..., 1, 0], m[..., 0, 0])
    return torch.stack([roll, pitch, yaw], -1)


Rot6DLayout = Literal["columns", "rows"]
"""Which two vectors of R a 6D rotation holds: ``columns`` (Zhou et al. 2019, plug_vla's default) or
``rows`` (pytorch3d's ``matrix_to_rotation_6d``, used by GalaxeaVLA / G0Tiny). The same six numbers
describe R under one layout and R^T under the other."""


def matrix_to_6d(m: Tensor, layout: Rot6DLayout = "columns") -> Tensor:
    """The first two columns (or rows) of R, flattened: continuous, unlike quaternions."""
    if layout == "rows":
        return torch.cat([m[..., 0, :], m[..., 1, :]], -1)
    return torch.cat([m[..., :, 0], m[..., :, 1]], -1)


def rot6d_to_matrix(d: Tensor, layout: Rot6DLayout = "columns") -> Tensor:
    """Gram-Schmidt of the two 6D vectors into R's first two columns (or rows); the third is their cross."""
    a1, a2 = d[..., :3], d[..., 3:6]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(EPS)
    b2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = b2 / b2.norm(dim=-1, keepdim=True).clamp_min(EPS)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], -2 if layout == "rows" else -1)


RotationRepr = Literal["quat_xyzw", "quat_wxyz", "axis_angle", "euler_xyz", "matrix"]
ROT_DIMS: dict[str, int] = {"quat_xyzw": 4, "quat_wxyz": 4, "axis_angle": 3, "euler_xyz": 3, "matrix": 9}


def to_matrix(x: Tensor, repr: RotationRepr) -> Tensor:
    if repr == "quat_xyzw":
        return quat_to_matrix(x, "xyzw")
    if repr == "quat_wxyz":
        return quat_to_matrix(x, "wxyz")
    if repr == "axis_angle":
        return axis_angle_to_matrix(x)
    if repr == "euler_xyz":
        return euler_xyz_to_matrix(x)
    return x.reshape(*x.shape[:-1], 3, 3)


def from_matrix(m: Tensor, repr: RotationRepr) -> Tensor:
    if repr == "quat_xyzw":
        return matrix_to_quat(m, "xyzw")
    if repr == "quat_wxyz":
        return matrix_to_quat(m, "wxyz")
    if repr == "axis_angle":
        return matrix_to_axis_angle(m)
    if repr == "euler_xyz":
        return matrix_to_euler_xyz(m)
    return m.reshape(*m.shape[:-2], 9)


def to_6d(x: Tensor, repr: RotationRepr, layout: Rot6DLayout = "columns") -> Tensor:
    return matrix_to_6d(to_matrix(x, repr), layout)


def from_6d(d: Tensor, repr: RotationRepr, layout: Rot6DLayout = "columns") -> Tensor:
    return from_matrix(rot6d_to_matrix(d, layout), repr)


# --- relative actions (absolute target <-> offset from the current state), rotation as 6D ------

RelativeMode = Literal["delta", "se3"]


def _split(x: Tensor, repr: RotationRepr, rot_start: int) -> tuple[Tensor, Tensor, Tensor]:
    n = ROT_DIMS[repr]
    return x[..., :rot_start], to_matrix(x[..., rot_start : rot_start + n], repr), x[..., rot_start + n :]


def to_model(
    x: Tensor,
    repr: RotationRepr | None,
    rot_start: int = 0,
    ref: Tensor | None = None,
    mode: RelativeMode = "delta",
    layout: Rot6DLayout = "columns",
) -> Tensor:
    """Raw vector -> model space (before normalization): rotation to 6D, optionally relative to ``ref``.

    ``delta``: plain differences, and for the rotation R_ref^T R (a difference of quaternions or
    Euler angles is not a rotation). ``se3``: T_ref^-1 T, i.e. additionally the position (the 3 dims
    just before ``rot_start``) expressed in the reference frame, as GalaxeaVLA's RelativePoseTransform.
    ``ref`` broadcasts against ``x`` (e.g. (B, 1, D) state against a (B, H, D) action chunk).
    """
    if repr is None:
        return x if ref is None else x - ref
    a, r, b = _split(x, repr, rot_start)
    if ref is not None:
        ra, rr, rb = _split(ref, repr, rot_start)
        rr_t = rr.transpose(-1, -2)
        if mode == "se3":
            p0 = rot_start - 3
            p_rel = (rr_t @ (a[..., p0:] - ra[..., p0:]).unsqueeze(-1)).squeeze(-1)
            a = torch.cat([a[..., :p0] - ra[..., :p0], p_rel], -1)
        else:
            a = a - ra
        b = b - rb
        r = rr_t @ r
    return torch.cat([a, matrix_to_6d(r, layout), b], -1)


def from_model(
    m: Tensor,
    repr: RotationRepr | None,
    rot_start: int = 0,
    ref: Tensor | None = None,
    mode: RelativeMode = "delta",
    layout: Rot6DLayout = "columns",
) -> Tensor:
    """Exact inverse of :func:`to_model` (6D is re-orthonormalized, so any 6D decodes to a rotation)."""
    if repr is None:
        return m if ref is None else m + ref
    a, b = m[..., :rot_start], m[..., rot_start + 6 :]
    r = rot6d_to_matrix(m[..., rot_start : rot_start + 6], layout)
    if ref is not None:
        ra, rr, rb = _split(ref, repr, rot_start)
        if mode == "se3":
            p0 = rot_start - 3
            p_abs = (rr @ a[..., p0:].unsqueeze(-1)).squeeze(-1) + ra[..., p0:]
            a = torch.cat([a[..., :p0] + ra[..., :p0], p_abs], -1)
        else:
            a = a + ra
        b = b + rb
        r = rr @ r
    return torch.cat([a, from_matrix(r, repr), b], -1)
