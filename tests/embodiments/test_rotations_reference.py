"""Rotations, 6D and relative poses against scipy (and pinocchio for SE(3)), not against ourselves.

test_rotations.py checks round trips through plug_vla.embodiments.transforms; a convention flipped
on both sides (a transposed matrix, wxyz read as xyzw, intrinsic for extrinsic Euler) would pass
it. Here every representation the embodiments accept (``ROT_DIMS``) and every 6D convention
transforms declares is compared with an independent library on scipy's random rotations.
"""

from __future__ import annotations

import inspect

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from plug_vla.embodiments import transforms as T

REPRS = list(T.ROT_DIMS)
N = 200


def scipy_rotations(n: int = N, seed: int = 0) -> Rotation:
    return Rotation.random(n, random_state=seed)


def as_repr(r: Rotation, repr: str) -> np.ndarray:
    """scipy's own encoding of each representation name the embodiments accept."""
    if repr == "quat_xyzw":
        return r.as_quat(canonical=True)
    if repr == "quat_wxyz":
        return r.as_quat(canonical=True, scalar_first=True)
    if repr == "axis_angle":
        return r.as_rotvec()
    if repr == "euler_xyz":  # roll, pitch, yaw about the fixed x, y, z axes (extrinsic: lowercase)
        return r.as_euler("xyz")
    if repr == "matrix":
        return r.as_matrix().reshape(-1, 9)
    raise AssertionError(f"the test knows no scipy encoding of {repr!r}: add one")


def t64(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)


@pytest.mark.parametrize("repr", REPRS)
def test_to_matrix_matches_scipy(repr: str) -> None:
    r = scipy_rotations()
    torch.testing.assert_close(
        T.to_matrix(t64(as_repr(r, repr)), repr), t64(r.as_matrix()), rtol=0, atol=1e-10
    )


@pytest.mark.parametrize("repr", REPRS)
def test_from_matrix_matches_scipy(repr: str) -> None:
    r = scipy_rotations(seed=1)
    got = T.from_matrix(t64(r.as_matrix()), repr)
    torch.testing.assert_close(got, t64(as_repr(r, repr)), rtol=0, atol=1e-9)


def sixd_conventions() -> list[str]:
    """The 6D layouts transforms declares (a ``Literal``/tuple named like ``*6D*Layout`` or
    ``*6d*conventions``: today ``Rot6DLayout`` = columns, rows), else Zhou et al.'s columns."""
    for name, value in vars(T).items():
        if "6d" in name.lower() and ("conv" in name.lower() or "layout" in name.lower()):
            args = getattr(value, "__args__", None) or (value if isinstance(value, tuple | list) else None)
            if args:
                return [str(a) for a in args]
    return ["columns"]


def sixd_reference(m: np.ndarray, convention: str) -> np.ndarray:
    """First two columns (Zhou et al. 2019) or first two rows (GalaxeaVLA's G0Tiny), flattened."""
    if "row" in convention:
        return np.concatenate([m[:, 0, :], m[:, 1, :]], -1)
    return np.concatenate([m[:, :, 0], m[:, :, 1]], -1)


def call_6d(fn, x: torch.Tensor, convention: str) -> torch.Tensor:  # type: ignore[no-untyped-def]
    params = inspect.signature(fn).parameters
    kw = next((k for k in params if "conv" in k or k in ("layout", "rows")), None)
    if convention == "columns" and kw is None:
        return fn(x)
    assert kw is not None, f"{fn.__name__} takes no 6D convention argument; {convention!r} is declared"
    return fn(x, **{kw: convention if kw != "rows" else "row" in convention})


@pytest.mark.parametrize("convention", sixd_conventions())
def test_6d_matches_the_declared_layout_and_decodes_by_gram_schmidt(convention: str) -> None:
    r = scipy_rotations(seed=2)
    m = r.as_matrix()
    d6 = call_6d(T.matrix_to_6d, t64(m), convention)
    torch.testing.assert_close(d6, t64(sixd_reference(m, convention)), rtol=0, atol=1e-12)
    # a perturbed 6D decodes to the rotation Gram-Schmidt gives, written out with numpy
    noisy = sixd_reference(m, convention) + 0.1 * np.random.default_rng(0).standard_normal((N, 6))
    a1, a2 = noisy[:, :3], noisy[:, 3:]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    b2 = a2 - (b1 * a2).sum(-1, keepdims=True) * b1
    b2 /= np.linalg.norm(b2, axis=-1, keepdims=True)
    basis = np.stack([b1, b2, np.cross(b1, b2)], -1)  # as columns
    want = basis.transpose(0, 2, 1) if "row" in convention else basis
    got = call_6d(T.rot6d_to_matrix, t64(noisy), convention)
    torch.testing.assert_close(got, t64(want), rtol=0, atol=1e-10)
    assert np.allclose(Rotation.from_matrix(want).as_matrix(), want, atol=1e-9)  # a proper rotation


def poses(n: int, repr: str, seed: int) -> tuple[np.ndarray, Rotation, np.ndarray]:
    """(raw vectors xyz + rotation + 2 extra dims, their scipy rotations, positions)."""
    rng = np.random.default_rng(seed)
    r = Rotation.random(n, random_state=seed + 100)
    p = rng.standard_normal((n, 3))
    extra = rng.standard_normal((n, 2))
    return np.concatenate([p, as_repr(r, repr), extra], -1), r, p


@pytest.mark.parametrize("repr", [r for r in REPRS if r != "matrix"] + ["matrix"])
def test_delta_relative_action_matches_scipy(repr: str) -> None:
    """delta: position and extra dims as differences, rotation as R_ref^-1 R (scipy composition)."""
    x, rx, px = poses(N, repr, 0)
    ref, rr, pr = poses(N, repr, 1)
    m = T.to_model(t64(x), repr, 3, t64(ref), "delta")
    torch.testing.assert_close(m[:, :3], t64(px - pr), rtol=0, atol=1e-12)
    rel = (rr.inv() * rx).as_matrix()
    torch.testing.assert_close(T.rot6d_to_matrix(m[:, 3:9]), t64(rel), rtol=0, atol=1e-9)
    torch.testing.assert_close(m[:, 9:], t64(x[:, -2:] - ref[:, -2:]), rtol=0, atol=1e-12)
    back = T.from_model(m, repr, 3, t64(ref), "delta")
    torch.testing.assert_close(T.to_matrix(back[:, 3:-2], repr), t64(rx.as_matrix()), rtol=0, atol=1e-9)


@pytest.mark.parametrize("repr", [r for r in REPRS if r != "matrix"])
def test_se3_relative_pose_matches_pinocchio(repr: str) -> None:
    """se3: T_ref^-1 T computed by pinocchio's SE3 (GalaxeaVLA's RelativePoseTransform)."""
    import pinocchio as pin  # a hard dependency (pyproject "pin")

    x, rx, px = poses(40, repr, 2)
    ref, rr, pr = poses(40, repr, 3)
    m = T.to_model(t64(x), repr, 3, t64(ref), "se3").numpy()
    for i in range(40):
        rel = pin.SE3(rr[i].as_matrix(), pr[i]).inverse() * pin.SE3(rx[i].as_matrix(), px[i])
        np.testing.assert_allclose(m[i, :3], rel.translation, rtol=0, atol=1e-9)
        np.testing.assert_allclose(T.rot6d_to_matrix(t64(m[i, 3:9])).numpy(), rel.rotation, rtol=0, atol=1e-9)
    back = T.from_model(t64(m), repr, 3, t64(ref), "se3").numpy()
    np.testing.assert_allclose(back[:, :3], px, rtol=0, atol=1e-9)
    torch.testing.assert_close(T.to_matrix(t64(back[:, 3:-2]), repr), t64(rx.as_matrix()), rtol=0, atol=1e-9)
