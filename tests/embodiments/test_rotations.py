"""Rotation representations <-> 6D, relative poses and normalizers: each inverse is exact."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from plug_vla.embodiments.transforms import (
    ROT_DIMS,
    Normalizer,
    StatsError,
    from_6d,
    from_matrix,
    from_model,
    rot6d_to_matrix,
    to_6d,
    to_matrix,
    to_model,
)

REPRS = list(ROT_DIMS)


def random_rotations(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return rot6d_to_matrix(torch.randn(n, 6, generator=g, dtype=torch.float64))


@pytest.mark.parametrize("repr", REPRS)
def test_representation_6d_roundtrip(repr) -> None:
    r = random_rotations(500)
    x = from_matrix(r, repr)
    assert x.shape == (500, ROT_DIMS[repr])
    d6 = to_6d(x, repr)
    assert d6.shape == (500, 6)
    back = from_6d(d6, repr)
    torch.testing.assert_close(to_matrix(back, repr), r, atol=1e-9, rtol=0)
    if repr.startswith("quat"):  # q and -q are one rotation; we return the w >= 0 one
        w = back[:, 0] if repr == "quat_wxyz" else back[:, 3]
        assert (w >= 0).all()
        torch.testing.assert_close(
            torch.minimum((back - x).abs().amax(-1), (back + x).abs().amax(-1)),
            torch.zeros(500, dtype=torch.float64),
            atol=1e-9,
            rtol=0,
        )
    else:
        torch.testing.assert_close(back, x, atol=1e-9, rtol=0)


def test_rotation_matrices_are_proper() -> None:
    r = random_rotations(100, seed=1)
    torch.testing.assert_close(r @ r.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(100, 3, 3))
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(100, dtype=torch.float64))


def test_axis_angle_near_zero_and_pi() -> None:
    small = torch.tensor([[1e-10, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(from_6d(to_6d(small, "axis_angle"), "axis_angle"), small, atol=1e-9, rtol=0)
    near_pi = torch.tensor([[np.pi - 1e-4, 0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(
        to_matrix(from_6d(to_6d(near_pi, "axis_angle"), "axis_angle"), "axis_angle"),
        to_matrix(near_pi, "axis_angle"),
        atol=1e-7,
        rtol=0,
    )


def _pose(n: int, repr: str, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.cat(
        [
            torch.randn(n, 3, generator=g, dtype=torch.float64),
            from_matrix(random_rotations(n, seed), repr),
            torch.randn(n, 2, generator=g, dtype=torch.float64),
        ],
        -1,
    )  # xyz, rotation, 2 extra dims


def _h(p: torch.Tensor, repr: str) -> torch.Tensor:
    m = torch.eye(4, dtype=torch.float64).repeat(*p.shape[:-1], 1, 1)
    m[..., :3, :3] = to_matrix(p[..., 3 : 3 + ROT_DIMS[repr]], repr)
    m[..., :3, 3] = p[..., :3]
    return m


@pytest.mark.parametrize("repr", ["quat_xyzw", "quat_wxyz", "euler_xyz", "axis_angle"])
@pytest.mark.parametrize("mode", ["delta", "se3"])
def test_relative_pose_roundtrip_over_a_chunk(repr, mode) -> None:
    target = _pose(40, repr, 1).view(10, 4, -1)  # (B, H, D) chunk
    ref = _pose(10, repr, 2)[:, None]  # (B, 1, D) current state
    m = to_model(target, repr, 3, ref, mode)
    assert m.shape == (10, 4, 3 + 6 + 2)
    back = from_model(m, repr, 3, ref, mode)
    torch.testing.assert_close(_h(back, repr), _h(target, repr), atol=1e-9, rtol=0)
    torch.testing.assert_close(back[..., -2:], target[..., -2:])


def test_se3_mode_is_the_pose_in_the_reference_frame() -> None:
    """GalaxeaVLA's RelativePoseTransform: T_rel = T_base^-1 @ T_target."""
    target, base = _pose(20, "quat_xyzw", 3), _pose(20, "quat_xyzw", 4)
    m = to_model(target, "quat_xyzw", 3, base, "se3")
    rel = torch.linalg.inv(_h(base, "quat_xyzw")) @ _h(target, "quat_xyzw")
    torch.testing.assert_close(m[:, :3], rel[:, :3, 3])
    torch.testing.assert_close(rot6d_to_matrix(m[:, 3:9]), rel[:, :3, :3])
    # identical poses are the identity: zero translation, 6D of the identity
    same = to_model(base, "quat_xyzw", 3, base, "se3")
    torch.testing.assert_close(same[:, :3], torch.zeros(20, 3, dtype=torch.float64), atol=1e-12, rtol=0)


STATS = {
    "mean": [1.0, -2.0, 0.5],
    "std": [2.0, 0.5, 1.0],
    "min": [-1.0, -5.0, 0.0],
    "max": [3.0, 1.0, 1.0],
    "q01": [-0.9, -4.0, 0.1],
    "q99": [2.9, 0.5, 0.9],
}


@pytest.mark.parametrize("mode", ["mean_std", "min_max", "q01_q99", "fixed", "identity"])
def test_normalizer_inverse_is_exact(mode) -> None:
    n = Normalizer("k", mode, STATS, 3, skip_dims=(2,), fixed_range=(0.0, 100.0))
    x = torch.randn(8, 5, 3) * 10
    y = n(x)
    torch.testing.assert_close(n.inverse(y), x, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(y[..., 2], x[..., 2])  # the per-dim exception passes through
    if mode == "min_max":  # the stats' range lands on [-1, 1]
        ends = n(torch.tensor([[STATS["min"][:2] + [0.0], STATS["max"][:2] + [0.0]]]))
        torch.testing.assert_close(ends[0, :, :2], torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))


def test_fixed_range_maps_gripper_0_100_to_unit_interval() -> None:
    n = Normalizer("gripper", "fixed", None, 1, fixed_range=(0.0, 100.0))
    out = n(torch.tensor([[0.0], [50.0], [100.0]]))
    torch.testing.assert_close(out, torch.tensor([[-1.0], [0.0], [1.0]]))


def test_stepwise_stats_normalize_each_chunk_step() -> None:
    mean = np.arange(8, dtype=float).reshape(4, 2)
    n = Normalizer("a", "mean_std", {"mean": mean, "std": np.ones((4, 2))}, 2)
    x = torch.as_tensor(mean, dtype=torch.float32).expand(3, 4, 2)
    torch.testing.assert_close(n(x), torch.zeros(3, 4, 2))
    torch.testing.assert_close(n(x[:, :2]), torch.zeros(3, 2, 2))  # a shorter chunk uses the first steps
    with pytest.raises(StatsError, match="chunk steps"):
        n(torch.zeros(3, 5, 2))


@pytest.mark.parametrize(
    ("stats", "match"),
    [
        ({"mean": [0.0, float("nan")], "std": [1.0, 1.0]}, "NaN"),
        ({"mean": [0.0, 0.0], "std": [1.0, 0.0]}, "zero variance in dims \\[1\\]"),
        ({"mean": [0.0], "std": [1.0]}, "expected 2 values"),
        ({"mean": [0.0, 0.0]}, "needs 'std'"),
    ],
)
def test_bad_stats_are_rejected(stats, match) -> None:
    with pytest.raises(StatsError, match=match):
        Normalizer("k", "mean_std", stats, 2)
