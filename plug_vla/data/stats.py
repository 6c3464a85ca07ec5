"""Normalization stats in model space.

LeRobot's ``meta/stats.json`` describes raw columns. Once a key is turned into 6D rotations, made
relative to the state, or normalized per chunk step, those numbers no longer describe what the
model sees, and normalizing with them is the train/deploy mismatch peers' issue trackers are full
of. ``model_space_stats`` streams only the vector columns (never images) episode by episode through
the embodiment's own forward transforms (``Embodiment.to_model_space``, the code ``encode`` runs)
and returns stats keyed the way ``Embodiment.set_stats`` looks them up (``group:key:start:dim``).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from plug_vla.embodiments.base import Embodiment, VectorKey
from plug_vla.embodiments.transforms import StatsError

STAT_NAMES = ("mean", "std", "min", "max", "q01", "q99")


@dataclass
class _Acc:
    """Exact running moments plus a uniform bottom-k sample of rows for the quantiles.

    Rows are (D,) or, for stepwise keys, (H, D); invalid (padded) chunk steps count nowhere.
    """

    max_samples: int
    rng: np.random.Generator
    n: np.ndarray | None = None
    s: np.ndarray | None = None
    ss: np.ndarray | None = None
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None
    sample: np.ndarray | None = None
    sample_keys: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def add(self, x: np.ndarray, valid: np.ndarray) -> None:
        """x: (N, *row) values, valid: (N, *row[:-1]) bool."""
        v = valid[..., None]
        if self.n is None:
            row = x.shape[1:]
            self.n, self.s, self.ss = np.zeros((*row[:-1], 1)), np.zeros(row), np.zeros(row)
            self.lo, self.hi = np.full(row, np.inf), np.full(row, -np.inf)
        assert self.s is not None and self.ss is not None and self.lo is not None and self.hi is not None
        xz = np.where(v, x, 0.0)
        self.n += v.sum(0)
        self.s += xz.sum(0)
        self.ss += (xz * xz).sum(0)
        self.lo = np.minimum(self.lo, np.where(v, x, np.inf).min(0))
        self.hi = np.maximum(self.hi, np.where(v, x, -np.inf).max(0))
        rows = np.where(v, x, np.nan).astype(np.float32)
        keys = self.rng.random(len(rows))
        if self.sample is not None:
            rows, keys = np.concatenate([self.sample, rows]), np.concatenate([self.sample_keys, keys])
        if len(rows) > self.max_samples:
            keep = np.argpartition(keys, self.max_samples)[: self.max_samples]
            rows, keys = rows[keep], keys[keep]
        self.sample, self.sample_keys = rows, keys

    def result(self) -> dict[str, np.ndarray]:
        assert self.n is not None and self.s is not None and self.ss is not None and self.sample is not None
        n = np.maximum(self.n, 1.0)
        mean = self.s / n
        std = np.sqrt(np.maximum(self.ss / n - mean * mean, 0.0))
        allv = self.sample.astype(np.float64)
        q01, q99 = np.nanquantile(allv, 0.01, axis=0), np.nanquantile(allv, 0.99, axis=0)
        return {
            "mean": mean,
            "std": std,
            "min": self.lo,
            "max": self.hi,
            "q01": q01,
            "q99": q99,
            "count": np.atleast_1d(self.n[..., 0]),
        }


def _datasets(dataset: Any) -> list[Any]:
    if isinstance(dataset, Sequence) and not hasattr(dataset, "hf_dataset"):
        return list(dataset)
    return [dataset]


def vector_columns(dataset: Any, keys: Sequence[str]) -> dict[str, np.ndarray]:
    """The vector columns of a LeRobotDataset (its selected episodes) as float64 arrays, no video decoding."""
    hf = dataset.hf_dataset
    missing = [k for k in keys if k not in hf.column_names]
    if missing:
        name = getattr(dataset, "repo_id", "?")
        raise StatsError(f"dataset {name}: no column(s) {missing}; has {hf.column_names}")
    tab = hf.with_format("numpy", columns=[*keys, "episode_index"])
    out: dict[str, np.ndarray] = {}
    for k in [*keys, "episode_index"]:
        col = tab[k]
        arr = np.stack(list(col)) if np.asarray(col).dtype.kind == "O" else np.asarray(col)
        if k == "episode_index":
            out[k] = arr.astype(np.int64).reshape(-1)
        else:  # LeRobot stores 1-wide features as scalars
            out[k] = arr.astype(np.float64).reshape(len(arr), -1)
    return out


def episodes_of(columns: Mapping[str, np.ndarray]) -> Iterator[tuple[int, slice]]:
    """(episode index, row slice) for each contiguous episode in the columns."""
    ep = columns["episode_index"]
    if len(ep) == 0:
        return
    cuts = np.flatnonzero(np.diff(ep)) + 1
    bounds = [0, *cuts.tolist(), len(ep)]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        yield int(ep[a]), slice(a, b)


def _chunks(x: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(T, D) episode -> (T, H, D) chunks clamped at the episode end like LeRobot, plus validity."""
    t = len(x)
    idx = np.arange(t)[:, None] + np.arange(horizon)[None, :]
    return x[np.minimum(idx, t - 1)], idx < t


def model_space_stats(
    embodiment: Embodiment,
    dataset: Any,
    horizon: int | None = None,
    *,
    max_quantile_samples: int = 200_000,
    check: bool = True,
    seed: int = 0,
) -> dict[str, dict[str, list]]:
    """mean/std/min/max/q01/q99 of every declared state and action key, in model space.

    dataset: a LeRobotDataset (its selected episodes, so pass the train split) or a list of them
    (several datasets of one embodiment). horizon: chunk length for relative and stepwise action
    keys (default ``embodiment.config.horizon``, else 1): an offset from the current state grows
    along the chunk, so its stats depend on the chunk length. Quantiles come from up to
    ``max_quantile_samples`` rows per key (exact for small datasets); moments are exact.
    check: raise StatsError on non-finite values (naming key and episodes) and on zero variance in
    dims that will be normalized (naming key and dims).
    """
    h = int(horizon or getattr(embodiment.config, "horizon", None) or 1)
    rng = np.random.default_rng(seed)
    groups = [("state", k) for k in embodiment.state_keys()]
    groups += [("action", k) for k in embodiment.action_keys()]
    groups = [(g, k) for g, k in groups if k.norm not in ("identity", "fixed", "fixed_galaxea")]
    accs = {k.stats_tag(g): _Acc(max_quantile_samples, rng) for g, k in groups}
    nonfinite: dict[str, set[int]] = {}
    derived = embodiment.derived_keys()
    cols_needed = sorted({k.key for _, k in groups} | {k.relative_to for _, k in groups if k.relative_to})
    read = sorted((set(cols_needed) - set(derived)) | set(embodiment.vector_keys()))
    for ds in _datasets(dataset):
        cols = vector_columns(ds, read)
        if derived:  # e.g. an EEF pose from joints: derived exactly as encode derives it
            tens = embodiment.derive({k: torch.from_numpy(v) for k, v in cols.items()})
            cols |= {
                k: torch.as_tensor(tens[k]).double().reshape(len(cols["episode_index"]), -1).numpy()
                for k in derived
            }
        for key in cols_needed:
            bad = ~np.isfinite(cols[key]).all(-1)
            if bad.any():
                nonfinite.setdefault(key, set()).update(np.unique(cols["episode_index"][bad]).tolist())
        for _ep, sl in episodes_of(cols):
            for g, vk in groups:
                _accumulate(embodiment, g, vk, cols, sl, h, accs[vk.stats_tag(g)])
    if check and nonfinite:
        lines = "; ".join(f"{k}: episodes {sorted(v)}" for k, v in sorted(nonfinite.items()))
        raise StatsError(f"{embodiment.name}: non-finite values in {lines}")
    out: dict[str, dict[str, list]] = {}
    for g, vk in groups:
        acc = accs[vk.stats_tag(g)]
        if acc.n is None:
            raise StatsError(f"{embodiment.name}: no rows for {g} key {vk.slice_name} (empty dataset?)")
        res = acc.result()
        if check:
            _check_variance(embodiment, g, vk, res)
        out[vk.stats_tag(g)] = {k: np.asarray(v).tolist() for k, v in res.items()}
    return out


def _accumulate(
    emb: Embodiment,
    group: str,
    vk: VectorKey,
    cols: Mapping[str, np.ndarray],
    sl: slice,
    horizon: int,
    acc: _Acc,
) -> None:
    x = cols[vk.key][sl]
    chunked = group == "action" and (vk.relative_to is not None or vk.stepwise)
    with torch.no_grad():
        if not chunked:
            m = emb.to_model_space(vk, torch.from_numpy(x)).double().numpy()
            acc.add(m, np.ones(len(m), dtype=bool))
            return
        xc, valid = _chunks(x, horizon)
        ref = None if vk.relative_to is None else torch.from_numpy(cols[vk.relative_to][sl])
        m = emb.to_model_space(vk, torch.from_numpy(xc), ref).double().numpy()  # (T, H, D)
    if vk.stepwise:
        acc.add(m, valid)
    else:
        acc.add(m.reshape(-1, m.shape[-1]), valid.reshape(-1))


def _check_variance(emb: Embodiment, group: str, vk: VectorKey, res: Mapping[str, np.ndarray]) -> None:
    if vk.norm.endswith("_galaxea"):  # GalaxeaVLA's normalizer maps a constant dim to x - lo, as G0Tiny
        return
    lo_hi = {"mean_std": ("mean", "std"), "min_max": ("min", "max"), "q01_q99": ("q01", "q99")}[vk.norm]
    spread = res["std"] if vk.norm == "mean_std" else res[lo_hi[1]] - res[lo_hi[0]]
    flat = np.asarray(spread).reshape(-1, vk.model_dim)
    bad = sorted({int(d) for d in np.where(flat <= 1e-12)[1].tolist()} - set(vk.skip_norm_dims))
    if bad:
        raise StatsError(
            f"{emb.name}: {group} key {vk.slice_name} has zero variance in model-space dims {bad} "
            f"({vk.norm}); a constant dim cannot be normalized: list it in skip_norm_dims or use a "
            "fixed range"
        )
