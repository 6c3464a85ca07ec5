"""Dataset preflight for ``plug-vla data inspect|validate|stats <dataset>``.

Reads a LeRobot v3.0 dataset's files directly (info.json, stats.json, tasks and episodes parquet,
data parquet columns, video files) rather than through LeRobotDataset, so a broken dataset yields a
list of problems instead of the first exception. Every problem names its key and its episodes,
because "NaN somewhere" is not actionable and "NaN in observation.state, episodes [17, 203]" is.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm.auto import tqdm

from plug_vla.data import sanity
from plug_vla.embodiments.base import Embodiment
from plug_vla.embodiments.transforms import StatsError

CONVERT_HINT = (
    "convert it with lerobot's converter: python -m lerobot.scripts.convert_dataset_v21_to_v30 "
    "--repo-id <repo_id> --root <dataset dir> --push-to-hub false"
)
NON_VECTOR = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


@dataclass(frozen=True)
class Problem:
    """One finding. ``severity`` "error": training would fail or learn from broken data; "warning":
    a heuristic of ``sanity.py`` (frozen_camera, gripper_stuck, camera_lag, action_units,
    action_frame, state_units, instruction) with the ``value`` it measured, for a person to judge."""

    kind: str  # version | missing_camera | missing_key | shape | timestamp | frame_index | nan | stats_nan
    #            zero_variance | missing_task | missing_video | video_span | video_decode | length
    #            model_stats | (warnings) frozen_camera | gripper_stuck | camera_lag | action_units
    #            action_frame | state_units | instruction
    key: str
    episodes: tuple[int, ...]
    message: str
    severity: str = "error"
    value: float | None = None

    def __str__(self) -> str:
        eps = _eps(self.episodes)
        tag = self.kind if self.severity == "error" else f"{self.kind} warning"
        return f"[{tag}] {self.key!r}: {self.message}" + (f" (episodes {eps})" if eps else "")


def errors(problems: Iterable[Problem]) -> list[Problem]:
    return [p for p in problems if p.severity == "error"]


class DatasetError(ValueError):
    """A dataset has problems that would make training fail or silently go wrong; lists them all."""

    def __init__(self, problems: Mapping[str, list[Problem]]) -> None:
        self.problems = dict(problems)
        n = sum(len(v) for v in self.problems.values())
        lines = [
            f"{n} dataset problem(s); training did not start (plug-vla data validate <root> lists them; "
            "data.validate=false skips this check):"
        ]
        for name, probs in self.problems.items():
            lines += [f"  {name}: {p}" for p in probs]
        super().__init__("\n".join(lines))


class MediaError(DatasetError):
    """A video frame that does not decode while training or predicting: one line naming the file and
    episode and the command that lists every damaged episode, never the decoder's traceback.

    Built from a plain message so that a DataLoader worker's copy (which torch re-creates as
    ``MediaError("Caught MediaError in DataLoader worker ... Original Traceback ...")``) keeps only
    the message itself."""

    def __init__(self, message: str) -> None:
        text = str(message)
        if "Original Traceback" in text and "MediaError: " in text:
            text = text.rsplit("MediaError: ", 1)[1].strip()
        ValueError.__init__(self, text)
        self.problems = {}


def check_datasets(data: Any, embodiment: Embodiment) -> list[Problem]:
    """Training's preflight: ``validate`` every dataset of a DataConfig; raise DatasetError on any
    error, print and return the warnings. Model-space stats are left to the datamodule, which
    computes them anyway; video is probed (first and last frame of every episode through lerobot's
    decoder), not decoded in full, so a large dataset starts quickly."""
    found: dict[str, list[Problem]] = {}
    warned: list[Problem] = []
    for spec in data.datasets:
        probs = validate(
            spec.root,
            spec.repo_id,
            embodiment=embodiment,
            tolerance_s=data.tolerance_s,
            model_stats=False,
            media="probe",
        )
        if errors(probs):
            found[f"dataset {spec.repo_id} ({spec.root})"] = errors(probs)
        for p in probs:
            if p.severity != "error":
                warned.append(p)
                print(f"dataset {spec.repo_id}: {p}", file=sys.stderr)
    if found:
        raise DatasetError(found)
    return warned


def _eps(eps: Iterable[int], limit: int = 20) -> str:
    e = sorted(set(int(x) for x in eps))
    return ", ".join(map(str, e[:limit])) + (f", ... ({len(e)} in all)" if len(e) > limit else "")


@dataclass
class DatasetFiles:
    """The parts of a dataset on disk that the checks read."""

    root: Path
    info: dict[str, Any]
    stats: dict[str, Any]
    tasks: pd.DataFrame
    episodes: pd.DataFrame

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    @property
    def features(self) -> dict[str, Any]:
        return dict(self.info.get("features", {}))

    def camera_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]

    def video_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") == "video"]

    def vector_keys(self) -> list[str]:
        return [
            k
            for k, f in self.features.items()
            if f.get("dtype", "").startswith("float") and k not in NON_VECTOR
        ]

    def all_episodes(self) -> tuple[int, ...]:
        return tuple(int(e) for e in self.episodes["episode_index"]) if len(self.episodes) else ()

    def data_columns(self, columns: list[str]) -> pa.Table:
        files = sorted((self.root / "data").glob("*/*.parquet"))
        if not files:
            raise FileNotFoundError(f"{self.root}: no data/*/*.parquet files")
        have = set(pq.read_schema(files[0]).names)
        cols = [c for c in columns if c in have]
        return pa.concat_tables([pq.read_table(f, columns=cols) for f in files])


def load_files(root: str | Path) -> DatasetFiles:
    root = Path(root)
    info_p = root / "meta" / "info.json"
    if not info_p.is_file():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    info = json.loads(info_p.read_text())
    stats_p = root / "meta" / "stats.json"
    stats = json.loads(stats_p.read_text()) if stats_p.is_file() else {}
    tasks_p = root / "meta" / "tasks.parquet"
    tasks = pd.read_parquet(tasks_p) if tasks_p.is_file() else pd.DataFrame({"task_index": []})
    ep_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    episodes = (
        pd.concat([pd.read_parquet(f) for f in ep_files], ignore_index=True)
        if ep_files
        else pd.DataFrame({"episode_index": []})
    )
    return DatasetFiles(root, info, stats, tasks, episodes)


def _vector(col: pa.ChunkedArray) -> np.ndarray:
    """A parquet column -> (N, D) float array (scalars become D = 1; ragged rows raise)."""
    arr = col.combine_chunks()
    if pa.types.is_fixed_size_list(arr.type):
        flat = arr.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
        return flat.reshape(len(arr), arr.type.list_size)
    if pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        return np.stack([np.asarray(v, dtype=np.float64) for v in arr.to_pylist()])
    return arr.to_numpy(zero_copy_only=False).astype(np.float64).reshape(-1, 1)


def _row_lengths(col: pa.ChunkedArray) -> np.ndarray:
    arr = col.combine_chunks()
    if pa.types.is_fixed_size_list(arr.type):
        return np.full(len(arr), arr.type.list_size)
    if pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        return np.asarray([0 if v is None else len(v) for v in arr.to_pylist()])
    return np.ones(len(arr), dtype=np.int64)


def _resolve(embodiment: Embodiment | str | None) -> Embodiment | None:
    if embodiment is None or isinstance(embodiment, Embodiment):
        return embodiment
    from plug_vla.core.registry import EMBODIMENTS

    cls = EMBODIMENTS.get(embodiment)
    return cls(cls.Config())


# ---------------------------------------------------------------------------------------------
def inspect(root: str | Path, repo_id: str | None = None) -> str:
    """A human summary: version, fps, sizes, features with shapes, cameras, tasks, episode lengths."""
    f = load_files(root)
    info = f.info
    lengths = f.episodes["length"].to_numpy() if "length" in f.episodes else np.zeros(0)
    lines = [
        f"dataset {repo_id or Path(root).name} at {Path(root)}",
        f"  format {info.get('codebase_version')}, {info.get('fps')} fps, robot {info.get('robot_type')}",
        f"  {info.get('total_episodes')} episodes, {info.get('total_frames')} frames, "
        f"{info.get('total_tasks')} tasks",
    ]
    if lengths.size:
        lines.append(
            f"  episode length min {lengths.min()} / mean {lengths.mean():.1f} / max {lengths.max()}"
        )
    lines.append("  features:")
    for k, ft in f.features.items():
        extra = ""
        if ft.get("dtype") == "video":
            vi = ft.get("info") or {}
            extra = f"  video {vi.get('video.codec')} {vi.get('video.pix_fmt')}"
        has_stats = "stats" if k in f.stats else "no stats"
        lines.append(
            f"    {k:<40} {ft.get('dtype'):<8} {tuple(ft.get('shape', ()))!s:<16} {has_stats}{extra}"
        )
    if len(f.tasks):
        names = [str(t) for t in f.tasks.index[:5]]
        more = f" (+{len(f.tasks) - 5} more)" if len(f.tasks) > 5 else ""
        lines.append("  tasks: " + "; ".join(repr(n) for n in names) + more)
    return "\n".join(lines)


def validate(
    root: str | Path,
    repo_id: str | None = None,
    embodiment: Embodiment | str | None = None,
    tolerance_s: float = 1e-4,
    model_stats: bool = True,
    media: str = "full",
    config: sanity.SanityConfig | None = None,
) -> list[Problem]:
    """Every problem found, each naming its key and episodes; an empty list means ready to train.

    embodiment: check its declared cameras and vector slices against the dataset, restrict the
    variance check to dims that will be normalized, and compute its model-space stats.
    media: "full" decodes every video frame (decoding errors, and the content heuristics of
    ``sanity.py``: frozen camera, camera lag); "probe" decodes each episode's first and last frame
    through lerobot's decoder (training's preflight); "none" reads no video.
    """
    emb = _resolve(embodiment)
    f = load_files(root)
    probs: list[Problem] = []
    every = f.all_episodes()
    version = str(f.info.get("codebase_version", "?"))
    if version != "v3.0":
        msg = f"codebase_version {version}, need v3.0; {CONVERT_HINT}"
        probs.append(Problem("version", "meta/info.json", (), msg))
        return probs
    feats = f.features
    if emb is not None:
        probs += _check_declared(emb, feats, every)
    probs += _check_rows(f, emb, tolerance_s)
    probs += _check_gripper_convention(f, emb)
    probs += _check_stats(f, emb, every)
    probs += _check_tasks(f)
    probs += _check_videos(f)
    probs += _check_content(f, emb, media, config or sanity.SanityConfig())
    blocking = ("missing_camera", "missing_key", "shape", "nan")
    if model_stats and emb is not None and not any(p.kind in blocking for p in probs):
        probs += _check_model_stats(root, repo_id, emb)
    return probs


def _check_declared(emb: Embodiment, feats: Mapping[str, Any], every: tuple[int, ...]) -> list[Problem]:
    out: list[Problem] = []
    derived = set(emb.derived_keys())
    for c in emb.cameras():
        if c.key not in feats:
            if not c.optional and not getattr(emb.config, "allow_missing_cameras", False):
                have = [k for k, ft in feats.items() if ft.get("dtype") in ("video", "image")]
                out.append(
                    Problem(
                        "missing_camera",
                        c.key,
                        every,
                        f"{emb.name} camera {c.name!r} is not in the dataset (cameras: {have})",
                    )
                )
            continue
        stored = tuple(int(x) for x in feats[c.key].get("shape", []))
        hwc = (c.shape[1], c.shape[2], c.shape[0])
        if stored not in (hwc, tuple(c.shape)):
            out.append(
                Problem(
                    "shape",
                    c.key,
                    every,
                    f"stored {stored} (H, W, C), {emb.name} camera {c.name!r} declares {hwc} "
                    "(set image_shapes in the embodiment config)",
                )
            )
    for group, keys in (("state", emb.state_keys()), ("action", emb.action_keys())):
        for vk in keys:
            if vk.key in derived:
                continue
            if vk.key not in feats:
                msg = f"{emb.name} {group} key is not in the dataset"
                out.append(Problem("missing_key", vk.key, every, msg))
                continue
            width = int(np.prod(feats[vk.key].get("shape", [1])))
            if width < vk.start + vk.dim:
                out.append(
                    Problem(
                        "shape",
                        vk.key,
                        every,
                        f"{width} dims stored, {emb.name} {group} slice {vk.slice_name} needs "
                        f"{vk.start + vk.dim}",
                    )
                )
    return out


def _check_rows(f: DatasetFiles, emb: Embodiment | None, tol: float) -> list[Problem]:
    out: list[Problem] = []
    vec_keys = f.vector_keys()
    tab = f.data_columns(["episode_index", "frame_index", "timestamp", *vec_keys])
    ep = tab["episode_index"].to_numpy()
    fi = tab["frame_index"].to_numpy()
    ts = tab["timestamp"].to_numpy().astype(np.float64)
    order = np.lexsort((fi, ep))
    ep, fi, ts = ep[order], fi[order], ts[order]
    drift_eps, worst, gap_eps = [], 0.0, []
    for e in np.unique(ep):
        m = ep == e
        t, k = ts[m], fi[m]
        d = np.abs(t - (t[0] + (k - k[0]) / f.fps)).max() if len(t) else 0.0
        if d > tol:
            drift_eps.append(int(e))
            worst = max(worst, float(d))
        if len(k) and not np.array_equal(k, np.arange(k[0], k[0] + len(k))):
            gap_eps.append(int(e))
    if drift_eps:
        out.append(
            Problem(
                "timestamp",
                "timestamp",
                tuple(drift_eps),
                f"frame timestamps drift from frame_index / fps ({f.fps} fps) by up to "
                f"{worst:.4f} s "
                f"(tolerance {tol} s); video frames would be fetched at the wrong times",
            )
        )
    if gap_eps:
        out.append(Problem("frame_index", "frame_index", tuple(gap_eps), "frame_index is not contiguous"))
    if "length" in f.episodes:
        counts = pd.Series(ep).value_counts()
        bad = [
            int(r.episode_index)
            for r in f.episodes.itertuples()
            if int(counts.get(int(r.episode_index), 0)) != int(r.length)
        ]
        if bad:
            msg = "episode length in metadata != rows in data"
            out.append(Problem("length", "meta/episodes", tuple(bad), msg))
    declared = {}
    if emb is not None:
        for vk in (*emb.state_keys(), *emb.action_keys()):
            declared[vk.key] = max(declared.get(vk.key, 0), vk.start + vk.dim)
    ep_rows = tab["episode_index"].to_numpy()
    for k in vec_keys:
        col = tab[k]
        lens = _row_lengths(col)
        want = int(np.prod(f.features[k].get("shape", [1])))
        wrong = np.unique(ep_rows[lens != want]).tolist()
        if wrong:
            widths = sorted(set(lens[lens != want].tolist()))
            msg = f"rows with {widths} values where info.json declares {want}"
            out.append(Problem("shape", k, tuple(wrong), msg))
            continue
        x = _vector(col)
        bad_rows = ~np.isfinite(x).all(-1)
        if bad_rows.any():
            eps = np.unique(ep_rows[bad_rows]).tolist()
            out.append(Problem("nan", k, tuple(eps), f"{int(bad_rows.sum())} rows hold NaN or Inf"))
    return out


def _norm_dims(emb: Embodiment | None, key: str, width: int) -> list[int] | None:
    """Raw dims of ``key`` that the embodiment normalizes with data stats (None: no embodiment)."""
    if emb is None:
        return None
    dims: set[int] = set()
    for vk in (*emb.state_keys(), *emb.action_keys()):
        if vk.key != key or vk.norm in ("identity", "fixed") or vk.needs_model_space_stats:
            continue  # model-space keys are checked in model space
        dims |= {vk.start + d for d in range(vk.dim) if d not in vk.skip_norm_dims}
    return sorted(d for d in dims if d < width)


def _check_stats(f: DatasetFiles, emb: Embodiment | None, every: tuple[int, ...]) -> list[Problem]:
    out: list[Problem] = []
    if not f.stats:
        return [Problem("stats_nan", "meta/stats.json", (), "no meta/stats.json (recompute stats)")]
    for k in f.vector_keys():
        st = f.stats.get(k)
        if st is None:
            out.append(Problem("stats_nan", k, (), "no entry in meta/stats.json"))
            continue
        nonfin = [
            n
            for n in ("mean", "std", "min", "max", "q01", "q99")
            if n in st and not np.isfinite(np.asarray(st[n], dtype=np.float64)).all()
        ]
        if nonfin:
            eps = _episodes_with_nonfinite_stats(f, k)
            out.append(Problem("stats_nan", k, eps or every, f"meta/stats.json {nonfin} hold NaN or Inf"))
            continue
        std = np.asarray(st.get("std", []), dtype=np.float64).reshape(-1)
        dims = _norm_dims(emb, k, len(std))
        check = range(len(std)) if dims is None else dims
        zero = [d for d in check if std[d] <= 1e-12]
        if zero:
            out.append(
                Problem(
                    "zero_variance",
                    k,
                    every,
                    f"zero variance in dims {zero}: normalizing them divides by zero "
                    "(skip_norm_dims or a fixed range if they are meant to be constant)",
                )
            )
    return out


def _episodes_with_nonfinite_stats(f: DatasetFiles, key: str) -> tuple[int, ...]:
    eps = []
    for n in ("mean", "std", "min", "max"):
        col = f"stats/{key}/{n}"
        if col in f.episodes:
            for e, v in zip(f.episodes["episode_index"], f.episodes[col], strict=True):
                if not np.isfinite(np.asarray(v, dtype=np.float64)).all():
                    eps.append(int(e))
    return tuple(sorted(set(eps)))


def _check_tasks(f: DatasetFiles) -> list[Problem]:
    out: list[Problem] = []
    known_idx = set(int(i) for i in f.tasks["task_index"]) if "task_index" in f.tasks else set()
    known_txt = {str(t) for t in f.tasks.index}
    tab = f.data_columns(["episode_index", "task_index"])
    ep, ti = tab["episode_index"].to_numpy(), tab["task_index"].to_numpy()
    missing = ~np.isin(ti, list(known_idx))
    if missing.any():
        out.append(
            Problem(
                "missing_task",
                "task_index",
                tuple(np.unique(ep[missing]).tolist()),
                f"task_index {sorted(set(ti[missing].tolist()))} not in meta/tasks.parquet",
            )
        )
    if "tasks" in f.episodes:
        bad, empty = [], []
        for e, ts in zip(f.episodes["episode_index"], f.episodes["tasks"], strict=True):
            names = [str(t) for t in (ts if ts is not None else [])]
            if not names or any(not n.strip() for n in names):
                empty.append(int(e))
            elif any(n not in known_txt for n in names):
                bad.append(int(e))
        if empty:
            msg = "episode has no (or an empty) instruction"
            out.append(Problem("missing_task", "tasks", tuple(empty), msg))
        if bad:
            msg = "episode instruction not in meta/tasks.parquet"
            out.append(Problem("missing_task", "tasks", tuple(bad), msg))
    return out


def _check_videos(f: DatasetFiles) -> list[Problem]:
    out: list[Problem] = []
    tmpl = f.info.get("video_path")
    for key in f.video_keys():
        missing, span = [], []
        for r in f.episodes.to_dict("records"):
            e = int(r["episode_index"])
            ci, fi = r.get(f"videos/{key}/chunk_index"), r.get(f"videos/{key}/file_index")
            if tmpl is None or ci is None or fi is None or pd.isna(ci):
                missing.append(e)
                continue
            path = f.root / tmpl.format(video_key=key, chunk_index=int(ci), file_index=int(fi))
            if not path.is_file():
                missing.append(e)
                continue
            t0, t1 = r.get(f"videos/{key}/from_timestamp"), r.get(f"videos/{key}/to_timestamp")
            if t0 is not None and t1 is not None and "length" in r:
                if abs((float(t1) - float(t0)) - int(r["length"]) / f.fps) > 1.5 / f.fps:
                    span.append(e)
        if missing:
            out.append(Problem("missing_video", key, tuple(missing), "video file missing for these episodes"))
        if span:
            out.append(Problem("video_span", key, tuple(span), "video span != episode length / fps"))
    return out


def _columns(f: DatasetFiles) -> sanity.Columns:
    """Every float vector column split by episode (frame order), with info.json's dim names."""
    keys = [k for k in f.vector_keys() if k in sanity.state_keys([k]) or k in sanity.action_keys([k])]
    tab = f.data_columns(["episode_index", "frame_index", *keys])
    ep, fi = tab["episode_index"].to_numpy(), tab["frame_index"].to_numpy()
    order = np.lexsort((fi, ep))
    ep = ep[order]
    cuts = np.flatnonzero(np.diff(ep)) + 1
    starts, stops = np.r_[0, cuts], np.r_[cuts, len(ep)]
    data: dict[str, dict[int, np.ndarray]] = {}
    names: dict[str, list[str]] = {}
    for k in keys:
        if k not in tab.column_names:
            continue
        try:
            x = _vector(tab[k])[order]
        except ValueError:
            continue  # ragged rows: _check_rows reports them
        if not np.isfinite(x).all():
            continue  # _check_rows reports NaN rows; the heuristics would only repeat it
        data[k] = {int(ep[a]): x[a:b] for a, b in zip(starts, stops, strict=True)}
        n = f.features[k].get("names")
        if isinstance(n, Mapping):
            n = next(iter(n.values()), None)
        names[k] = [str(v) for v in n] if isinstance(n, list) else []
    return sanity.Columns(data, names)


def _check_content(
    f: DatasetFiles, emb: Embodiment | None, media: str, cfg: sanity.SanityConfig
) -> list[Problem]:
    """The content checks of ``sanity.py``: undecodable video (error) and the heuristics (warnings)."""
    out: list[Problem] = []
    rows = f.episodes.to_dict("records")
    cols = _columns(f)
    pairs = sanity.gripper_pairs(cols, emb)
    grippers = {(a, d) for a, d, *_ in pairs} | {(s, j) for _, _, s, j, _ in pairs}
    fits = sanity.action_fits(cols, emb, grippers, cfg)
    out += sanity.check_gripper_stuck(Problem, cols, pairs, f.fps, cfg)
    out += sanity.check_action_frames(Problem, fits, emb)
    out += sanity.check_rotation_units(Problem, cols, emb)
    if "tasks" in f.episodes:
        tasks = {
            int(e): [str(t) for t in (ts if ts is not None else [])]
            for e, ts in zip(f.episodes["episode_index"], f.episodes["tasks"], strict=True)
        }
        out += sanity.check_instructions(Problem, tasks)
    if media == "probe":
        for key in f.video_keys():
            bad = sanity.probe_videos(f.root, f.info, rows, key)
            if bad:
                msg = (
                    f"video does not decode: {bad[min(bad)]}; training and predict would fail on these frames"
                )
                out.append(Problem("video_decode", key, tuple(sorted(bad)), msg))
    elif media == "full":
        video = {}
        keys = f.video_keys()
        for key in tqdm(keys, desc="decoding videos", disable=len(rows) * len(keys) < 200, leave=False):
            video[key] = sanity.episode_frames(f.root, f.info, rows, key, cfg.gray_width)
        out += sanity.check_media(Problem, video)
        out += sanity.check_frozen(Problem, video, cols, f.fps, cfg, grippers)
        out += sanity.check_lag(Problem, video, cols, fits, f.fps, cfg, grippers)
    elif media != "none":
        raise ValueError(f"validate: media={media!r}; use full, probe or none")
    return out


def _check_model_stats(root: str | Path, repo_id: str | None, emb: Embodiment) -> list[Problem]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from plug_vla.data.stats import model_space_stats

    try:
        ds = LeRobotDataset(repo_id or Path(root).name, root=root)
        model_space_stats(emb, ds)
    except StatsError as e:
        return [Problem("model_stats", ",".join(emb.vector_keys()), (), str(e))]
    return []


def stats(
    root: str | Path,
    repo_id: str | None = None,
    embodiment: Embodiment | str | None = None,
    horizon: int | None = None,
    as_json: bool = False,
) -> str:
    """Dataset stats (meta/stats.json), or with an embodiment the model-space stats it will use."""
    emb = _resolve(embodiment)
    if emb is None:
        data = {k: v for k, v in load_files(root).stats.items() if k not in NON_VECTOR}
    else:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from plug_vla.data.stats import model_space_stats

        ds = LeRobotDataset(repo_id or Path(root).name, root=root)
        data = model_space_stats(emb, ds, horizon=horizon)
    if as_json:
        return json.dumps(data, indent=1)
    lines = []
    for k, st in data.items():
        if not isinstance(st, Mapping) or "mean" not in st:
            continue
        lines.append(k)
        for n in ("mean", "std", "min", "max", "q01", "q99"):
            if n in st:
                a = np.asarray(st[n], dtype=np.float64)
                if a.size > 64:  # image stats: per channel summary only
                    a = a.reshape(-1)[:3]
                lines.append(f"  {n:<5} {np.array2string(a, precision=4, max_line_width=200, threshold=64)}")
    return "\n".join(lines)


def _check_gripper_convention(f: DatasetFiles, emb: Embodiment | None) -> list[Problem]:
    """The gripper values actually stored against the convention the embodiment declares for them
    (``plug_vla.embodiments.gripper``): data recorded as 1 open / 0 close but read as LIBERO's -1 open /
    +1 close (or the reverse) trains a policy that opens where it should close."""
    from plug_vla.embodiments.gripper import CONVENTIONS, TOL, contradiction, seen

    out: list[Problem] = []
    if emb is None:
        return out
    for g in emb.grippers():
        if g.key not in f.features:
            continue  # _check_declared reports the missing key
        tab = f.data_columns(["episode_index", g.key])
        if g.key not in tab.column_names:
            continue
        x = _vector(tab[g.key])
        if x.shape[1] <= g.index:
            continue  # _check_declared reports the width
        vals = x[:, g.index]
        why = contradiction(vals, g.convention)
        if why is None:
            continue
        others = [c for c in CONVENTIONS if c != g.convention and contradiction(vals, c) is None]
        fix = (
            f"set {g.option}={others[0]} in the embodiment config ({CONVENTIONS[others[0]]})"
            if others
            else "fix the recording: its gripper fits no known convention"
        )
        ep = tab["episode_index"].to_numpy()
        evidence = (vals < -TOL) if g.convention == "open_1_close_0" else (np.abs(vals) <= TOL)
        bad = (np.abs(vals) > 1 + TOL) | evidence
        out.append(
            Problem(
                "gripper_convention",
                f"{g.key}[{g.index}]",
                tuple(int(e) for e in np.unique(ep[bad])),
                f"{emb.name} declares {g.option}={g.convention} ({CONVENTIONS[g.convention]}), but the "
                f"stored values are {seen(vals)}: {why}; {fix}",
            )
        )
    return out
