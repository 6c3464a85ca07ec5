"""Genuine LeRobot v3.0 datasets with synthetic values in an embodiment's schema.

Tests, benchmarks and docs need real datasets (lerobot's own writer, parquet + mp4, meta/stats.json)
in a given robot's layout without a robot or simulator: valid rotations where a key declares one,
grippers inside their range, relative actions that follow the state, small images.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from plug_vla.embodiments.base import Embodiment, VectorKey
from plug_vla.embodiments.transforms import ROT_DIMS, from_matrix, rot6d_to_matrix


def vector_widths(embodiment: Embodiment) -> dict[str, int]:
    """Dataset key -> full vector width implied by every declared slice (derived keys excluded)."""
    widths: dict[str, int] = {}
    derived = set(embodiment.derived_keys())
    for vk in (*embodiment.state_keys(), *embodiment.action_keys()):
        if vk.key not in derived:
            widths[vk.key] = max(widths.get(vk.key, 0), vk.start + vk.dim)
    return widths


def lerobot_features(embodiment: Embodiment) -> dict[str, dict[str, Any]]:
    """The ``features`` mapping LeRobotDataset.create wants for this embodiment's keys."""
    feats: dict[str, dict[str, Any]] = {}
    for c in embodiment.cameras():
        ch, h, w = c.shape
        feats[c.key] = {"dtype": "video", "shape": (h, w, ch), "names": ["height", "width", "channels"]}
    for key, w in vector_widths(embodiment).items():
        feats[key] = {"dtype": "float32", "shape": (w,), "names": None}
    return feats


def _rotations(t: int, rng: np.random.Generator, step: float = 0.05) -> torch.Tensor:
    """A smooth random trajectory of t rotation matrices (small random increments)."""
    r = rot6d_to_matrix(torch.as_tensor(rng.normal(size=6)))
    out = []
    for _ in range(t):
        out.append(r)
        w = torch.as_tensor(rng.normal(scale=step, size=3))
        k = torch.tensor([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], dtype=torch.float64)
        r = torch.linalg.matrix_exp(k) @ r
    return torch.stack(out).double()


def _fill(vk: VectorKey, x: np.ndarray, rng: np.random.Generator) -> None:
    """Write plausible values for one declared slice into ``x`` (T, width) in place."""
    t = len(x)
    sl = slice(vk.start, vk.start + vk.dim)
    walk = rng.normal(size=(1, vk.dim)) + np.cumsum(rng.normal(scale=0.05, size=(t, vk.dim)), 0)
    x[:, sl] = walk
    if vk.norm in ("fixed", "fixed_galaxea") and vk.fixed_range is not None:
        lo, hi = vk.fixed_range
        x[:, sl] = lo + (hi - lo) * (0.5 + 0.45 * np.sin(np.linspace(0, 3, t)[:, None] + rng.uniform(0, 6)))
    if vk.norm == "identity" and vk.dim == 1 or vk.skip_norm_dims:
        dims = range(vk.dim) if vk.norm == "identity" else vk.skip_norm_dims
        phase = rng.uniform(0, 6)
        for d in dims:
            x[:, vk.start + d] = np.where(np.sin(np.linspace(0, 6, t) + phase + d) > 0, 1.0, -1.0)
    if vk.rotation is not None:
        n = ROT_DIMS[vk.rotation]
        rot = from_matrix(_rotations(t, rng), vk.rotation).numpy()
        x[:, vk.start + vk.rot_start : vk.start + vk.rot_start + n] = rot


def synthetic_episode(embodiment: Embodiment, frames: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Vector columns of one episode: states first, then actions (relative ones track the next state)."""
    widths = vector_widths(embodiment)
    cols = {k: np.zeros((frames, w)) for k, w in widths.items()}
    for vk in embodiment.state_keys():
        if vk.key in cols:
            _fill(vk, cols[vk.key], rng)
    for vk in embodiment.action_keys():
        x = cols[vk.key]
        _fill(vk, x, rng)
        if vk.relative_to is not None and vk.relative_to in cols:
            rs = vk.start if vk.ref_start is None else vk.ref_start
            ref = cols[vk.relative_to][:, rs : rs + vk.dim]
            nxt = np.concatenate([ref[1:], ref[-1:]], 0)
            keep = np.ones(vk.dim, dtype=bool)
            if vk.rotation is not None:
                keep[vk.rot_start : vk.rot_start + ROT_DIMS[vk.rotation]] = False
                x[:, vk.start : vk.start + vk.dim][:, ~keep] = nxt[:, ~keep]
            noise = rng.normal(scale=0.01, size=(frames, int(keep.sum())))
            x[:, vk.start : vk.start + vk.dim][:, keep] = nxt[:, keep] + noise
    return {k: v.astype(np.float32) for k, v in cols.items()}


def write_synthetic_dataset(
    embodiment: Embodiment,
    root: str | Path,
    repo_id: str | None = None,
    episodes: int = 2,
    frames: int | Sequence[int] = 10,
    fps: int | None = None,
    tasks: Sequence[str] = ("pick up the cube", "open the drawer"),
    seed: int = 0,
    vcodec: str = "h264",
    overwrite: bool = True,
) -> Path:
    """Write ``episodes`` episodes through lerobot's writer; returns ``root``.

    vcodec: h264 by default: lerobot 0.6.1's default SVT-AV1 encoder dies with SIGFPE on 16x16
    frames (and is slower on tiny ones); any lerobot codec name works for larger images.
    """
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if root.exists():
        if not overwrite:
            raise FileExistsError(f"{root} exists")
        shutil.rmtree(root)
    rng = np.random.default_rng(seed)
    fps = int(fps or embodiment.fps or 10)
    lengths = [frames] * episodes if isinstance(frames, int) else list(frames)
    preset = "ultrafast" if vcodec in ("h264", "hevc") else None
    ds = LeRobotDataset.create(
        repo_id or f"synthetic/{embodiment.name.replace(':', '_').lower()}",
        fps=fps,
        features=lerobot_features(embodiment),
        root=root,
        use_videos=True,
        rgb_encoder=RGBEncoderConfig(vcodec=vcodec, preset=preset),
    )
    cams = list(embodiment.cameras())
    try:
        for ep, n in enumerate(lengths):
            cols = synthetic_episode(embodiment, n, rng)
            base = {c.key: rng.integers(0, 256, size=(c.shape[1], c.shape[2], c.shape[0])) for c in cams}
            for i in range(n):
                frame: dict[str, Any] = {k: v[i] for k, v in cols.items()}
                for c in cams:  # a slowly drifting pattern: real video content, cheap to encode
                    frame[c.key] = ((base[c.key] + 7 * i) % 256).astype(np.uint8)
                frame["task"] = tasks[ep % len(tasks)]
                ds.add_frame(frame)
            ds.save_episode(parallel_encoding=False)
    finally:
        ds.finalize()
    return root
