"""Gripper conventions of robot datasets, declared rather than guessed.

Two conventions for the same LIBERO gripper exist side by side in public data:

- ``open_neg1_close_pos1``: LIBERO's own command (-1 open, +1 close). openpi's LIBERO LeRobot
  data and our LIBERO recorder keep it; openpi's client sends the model's value unchanged.
- ``open_1_close_0``: the IPEC-COMMUNITY ``*_no_noops_1.0.0_lerobot`` datasets StarVLA trains on,
  which StarVLA's LIBERO client reads as 1 = open, 0 = close and binarizes to LIBERO's command with
  ``1 - 2 * (g > 0.5)``.

A policy trained on one and evaluated with the other's mapping opens where it should close: a
silent 0%. So an embodiment declares the convention of its data (:class:`GripperDecl`), ``plug-vla
data validate`` compares the declaration with the values actually stored (:func:`contradiction`),
and evaluation maps the policy's gripper to the simulator's command (:func:`to_open_neg1_close_pos1`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

GripperConvention = Literal["open_neg1_close_pos1", "open_1_close_0"]
CONVENTIONS: dict[str, str] = {
    "open_neg1_close_pos1": "-1 = open, +1 = close (LIBERO's command; openpi's LIBERO data)",
    "open_1_close_0": "1 = open, 0 = close (StarVLA's IPEC-COMMUNITY LIBERO data)",
}
# values within this distance of a convention's levels count as that level (float32 storage, smoothing)
TOL = 0.05


@dataclass(frozen=True)
class GripperDecl:
    """One gripper dimension of a dataset vector and the convention its values follow.

    ``option`` names the embodiment config field that sets the convention, so an error can say
    exactly what to change (``embodiment.gripper_convention=open_1_close_0``).
    """

    key: str
    index: int
    convention: GripperConvention
    option: str


def contradiction(values: np.ndarray, convention: GripperConvention) -> str | None:
    """Why the stored gripper ``values`` cannot follow ``convention`` (None: they can).

    Only evidence counts: values below ``-TOL`` exist only in ``open_neg1_close_pos1``; values near 0
    with none below it only in ``open_1_close_0``. A column of +1 alone fits both (open in one,
    closed in the other) and is not flagged. Values outside [-1, 1] fit neither.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    lo, hi = float(v.min()), float(v.max())
    if lo < -1 - TOL or hi > 1 + TOL:
        return f"values span [{lo:.3g}, {hi:.3g}], outside [-1, 1]: neither gripper convention"
    negative = bool((v < -TOL).any())
    near_zero = bool((np.abs(v) <= TOL).any())
    if convention == "open_1_close_0" and negative:
        return "negative values exist only in open_neg1_close_pos1 data (-1 = open)"
    if convention == "open_neg1_close_pos1" and near_zero and not negative:
        return "values at 0 and none below it: this is open_1_close_0 data (0 = close)"
    return None


def seen(values: np.ndarray, limit: int = 6) -> str:
    """The distinct stored values (rounded), for error messages: ``{0.0: 412, 1.0: 380}``."""
    v = np.round(np.asarray(values, dtype=np.float64).reshape(-1), 3)
    uniq, counts = np.unique(v[np.isfinite(v)], return_counts=True)
    parts = [f"{u:g}: {c}" for u, c in zip(uniq[:limit], counts[:limit], strict=True)]
    more = f", ... ({len(uniq)} distinct)" if len(uniq) > limit else ""
    return "{" + ", ".join(parts) + more + "}"


def to_open_neg1_close_pos1(g: np.ndarray, convention: GripperConvention) -> np.ndarray:
    """The policy's gripper in its data's convention -> LIBERO's command (-1 open, +1 close).

    ``open_1_close_0`` is binarized as StarVLA's LIBERO client does (``1 - 2 * (g > 0.5)``);
    ``open_neg1_close_pos1`` is passed through as openpi's client does.
    """
    g = np.asarray(g, dtype=np.float32)
    if convention == "open_1_close_0":
        return (1.0 - 2.0 * (g > 0.5)).astype(np.float32)
    return g
