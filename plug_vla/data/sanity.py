"""Content checks of a dataset (``plug-vla data validate``): what its frames and values say.

``validate.py`` checks that a dataset is well formed; these checks look at what it holds, the
second source document's "data sanity pass": a camera that stopped updating, a gripper that never
moved in an episode although it was told to, frames that lag the commands, actions in other units
or another frame than the state, instructions that cannot describe a task, and video that does
not decode. Undecodable video is an error (training would die on it); the others are heuristics,
reported as warnings with the value they measured, so a user can judge them.

Everything is measured per episode from the raw columns and the decoded frames (downsampled to
gray), never through an embodiment's transforms, so a finding describes the files on disk.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ProblemFactory = Callable[..., Any]  # validate.Problem; passed in to keep this module below validate


@dataclass(frozen=True)
class SanityConfig:
    """Thresholds of the heuristics (each finding reports the value it measured against these)."""

    frozen_s: float = 0.5  # a camera unchanged this long while the robot moves is frozen
    frozen_diff: float = 0.5  # mean |pixel difference| (0..255, gray) under which frames count as equal
    lag_s: float = 0.2  # frames lagging the commands by this much or more are flagged
    max_lag_s: float = 1.0  # the lags searched
    lag_min_corr: float = 0.6  # the correlation a lag estimate needs to be trusted (see check_lag)
    stuck_fraction: float = 0.05  # a gripper moving less than this share of its range is stuck
    fit_r2: float = 0.8  # how well an action must follow the state to call it absolute or relative
    gray_width: int = 64  # frames are decoded at most this wide for the content checks


# ---------------------------------------------------------------------------------------------
# video decoding
@dataclass
class EpisodeFrames:
    """One camera's frames of one episode, gray float32 (T, h, w), or why they could not be read."""

    frames: np.ndarray | None
    error: str | None = None


def decode_video(path: Path, width: int) -> tuple[np.ndarray, np.ndarray, str | None]:
    """Every frame of one video file, gray and downsampled: (times s, frames (N, h, w), error).

    A decoder error part-way keeps the frames decoded so far: the episodes before the damage are
    still readable and only the later ones are reported.
    """
    import av

    times: list[float] = []
    frames: list[np.ndarray] = []
    err = None
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            w = int(stream.codec_context.width or width)
            h = int(stream.codec_context.height or width)
            scale = min(1.0, width / max(w, 1))
            sw, sh = max(1, round(w * scale)), max(1, round(h * scale))
            for fr in container.decode(stream):
                times.append(float(fr.time) if fr.time is not None else math.nan)
                frames.append(fr.reformat(width=sw, height=sh, format="gray").to_ndarray().astype(np.float32))
    except Exception as e:  # noqa: BLE001 - any decoder failure is the finding, with its text
        err = f"{type(e).__name__}: {e}"
    if not frames:
        return np.zeros(0), np.zeros((0, 1, 1), np.float32), err or "no frames decoded"
    return np.asarray(times), np.stack(frames), err


def episode_frames(
    root: Path, info: Mapping[str, Any], episodes: Sequence[Mapping[str, Any]], key: str, width: int
) -> dict[int, EpisodeFrames]:
    """Split each video file of ``key`` into its episodes' frames by from/to timestamps."""
    tmpl = info.get("video_path")
    fps = float(info["fps"])
    by_file: dict[Path, list[Mapping[str, Any]]] = {}
    for r in episodes:
        ci, fi = r.get(f"videos/{key}/chunk_index"), r.get(f"videos/{key}/file_index")
        if tmpl is None or ci is None or fi is None or (isinstance(ci, float) and math.isnan(ci)):
            continue
        path = root / tmpl.format(video_key=key, chunk_index=int(ci), file_index=int(fi))
        by_file.setdefault(path, []).append(r)
    out: dict[int, EpisodeFrames] = {}
    for path, rows in by_file.items():
        if not path.is_file():
            continue  # validate's missing_video
        times, frames, err = decode_video(path, width)
        for r in rows:
            e, n = int(r["episode_index"]), int(r["length"])
            t0 = float(r.get(f"videos/{key}/from_timestamp") or 0.0)
            sel = (times >= t0 - 0.5 / fps) & (times < t0 + (n - 0.5) / fps)
            got = int(sel.sum())
            if got < n:
                why = f"decoded {got} of {n} frames of {path.relative_to(root)}"
                out[e] = EpisodeFrames(None, why + (f" ({err})" if err else " (file truncated?)"))
            else:
                out[e] = EpisodeFrames(frames[sel][:n])
    return out


def probe_videos(
    root: Path, info: Mapping[str, Any], episodes: Sequence[Mapping[str, Any]], key: str
) -> dict[int, str]:
    """The quick check training's preflight runs, through lerobot's own decoder (what the data loader
    calls): each video file's first and last frame; only a file that fails is probed episode by
    episode (first and last frame of each) to name the damaged ones. Episode -> error text."""
    from lerobot.datasets.video_utils import decode_video_frames

    tmpl = info.get("video_path")
    fps = float(info["fps"])
    by_file: dict[Path, list[Mapping[str, Any]]] = {}
    for r in episodes:
        ci, fi = r.get(f"videos/{key}/chunk_index"), r.get(f"videos/{key}/file_index")
        if tmpl is None or ci is None or fi is None:
            continue
        path = root / tmpl.format(video_key=key, chunk_index=int(ci), file_index=int(fi))
        if path.is_file():
            by_file.setdefault(path, []).append(r)

    def span(r: Mapping[str, Any]) -> list[float]:
        t0 = float(r.get(f"videos/{key}/from_timestamp") or 0.0)
        return [t0, t0 + (int(r["length"]) - 1) / fps]

    def fails(path: Path, ts: list[float]) -> str | None:
        try:
            decode_video_frames(path, ts, 0.5 / fps, None, return_uint8=True)
        except Exception as e:  # noqa: BLE001 - the decoder's failure is the finding
            return f"{path.relative_to(root)}: {type(e).__name__}: {e}"
        return None

    bad: dict[int, str] = {}
    for path, rows in by_file.items():
        rows = sorted(rows, key=lambda r: float(r.get(f"videos/{key}/from_timestamp") or 0.0))
        if fails(path, [span(rows[0])[0], span(rows[-1])[1]]) is None:
            continue
        for r in rows:
            why = fails(path, span(r))
            if why:
                bad[int(r["episode_index"])] = why
    return bad


# ---------------------------------------------------------------------------------------------
# vector columns
@dataclass
class Columns:
    """Raw vector columns of the dataset split by episode: key -> episode -> (T, D) float64."""

    data: dict[str, dict[int, np.ndarray]]
    names: dict[str, list[str]] = field(default_factory=dict)

    def episodes(self) -> list[int]:
        eps: set[int] = set()
        for v in self.data.values():
            eps |= set(v)
        return sorted(eps)


def state_keys(keys: Iterable[str]) -> list[str]:
    return [k for k in keys if k.startswith("observation.") and not k.startswith("observation.images")]


def action_keys(keys: Iterable[str]) -> list[str]:
    return [k for k in keys if k == "action" or k.startswith("action.")]


def _pairs(cols: Columns, emb: Any | None) -> list[tuple[str, int, str, int]]:
    """(action key, action dim, state key, state dim) believed to describe the same quantity.

    From the embodiment's ``relative_to`` where declared; otherwise ``action.X`` with
    ``observation.state.X`` and ``action`` with ``observation.state``, dim by dim.
    """
    pairs: list[tuple[str, int, str, int]] = []
    seen: set[tuple[str, int]] = set()
    if emb is not None:
        for vk in emb.action_keys():
            if vk.relative_to and vk.key in cols.data and vk.relative_to in cols.data:
                rs = vk.start if vk.ref_start is None else vk.ref_start
                for d in range(vk.dim):
                    pairs.append((vk.key, vk.start + d, vk.relative_to, rs + d))
                    seen.add((vk.key, vk.start + d))
    for a in action_keys(cols.data):
        s = "observation.state" + a[len("action") :]
        if s not in cols.data:
            continue
        wa = next(iter(cols.data[a].values())).shape[1]
        ws = next(iter(cols.data[s].values())).shape[1]
        pairs += [(a, d, s, d) for d in range(min(wa, ws)) if (a, d) not in seen]
    return pairs


def _binary(x: np.ndarray) -> bool:
    """A command with at most two levels (a gripper open/close), however many frames."""
    vals = np.unique(np.round(x[np.isfinite(x)], 6))
    return 1 < len(vals) <= 2


def _r2(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """R^2 and slope of the least-squares line y = k x + b (0, 0 when either does not vary)."""
    if len(x) < 3 or np.ptp(x) <= 1e-12 or np.ptp(y) <= 1e-12:
        return 0.0, 0.0
    c = np.cov(x, y)
    if c[0, 0] <= 0 or c[1, 1] <= 0:
        return 0.0, 0.0
    return float(c[0, 1] ** 2 / (c[0, 0] * c[1, 1])), float(c[0, 1] / c[0, 0])


@dataclass(frozen=True)
class Fit:
    """How one action dim follows its state dim in one episode."""

    mode: str  # absolute (a_t ~ s_t+1) | relative (a_t ~ s_t+1 - s_t) | unknown
    r2: float
    slope: float  # state per action unit in that mode


def fit_action(a: np.ndarray, s: np.ndarray, min_r2: float) -> Fit:
    """Absolute targets predict the next state, relative ones its change; the better line wins."""
    x = a[:-1]
    r2a, ka = _r2(x, s[1:])
    r2d, kd = _r2(x, s[1:] - s[:-1])
    if max(r2a, r2d) < min_r2:
        return Fit("unknown", max(r2a, r2d), 0.0)
    return Fit("absolute", r2a, ka) if r2a >= r2d else Fit("relative", r2d, kd)


# ---------------------------------------------------------------------------------------------
# the checks
def check_media(problem: ProblemFactory, video: Mapping[str, Mapping[int, EpisodeFrames]]) -> list[Any]:
    """``video_decode`` (an error): episodes whose frames cannot all be decoded."""
    out = []
    for key, eps in video.items():
        bad = {e: f.error for e, f in eps.items() if f.error}
        if bad:
            first = bad[min(bad)]
            msg = f"video does not decode: {first}; training and predict would fail on these frames"
            out.append(problem("video_decode", key, tuple(sorted(bad)), msg))
    return out


def _speed(cols: Columns, ep: int, grippers: set[tuple[str, int]]) -> np.ndarray | None:
    """Per-step state motion (T-1,), each dim scaled by its typical step over the dataset."""
    parts = []
    for k in state_keys(cols.data):
        if ep not in cols.data[k]:
            continue
        x = cols.data[k][ep]
        steps = np.concatenate([np.abs(np.diff(v, axis=0)) for v in cols.data[k].values() if len(v) > 1])
        scale = steps.mean(0) if len(steps) else np.ones(x.shape[1])
        keep = [d for d in range(x.shape[1]) if scale[d] > 1e-12 and (k, d) not in grippers]
        if keep and len(x) > 1:
            parts.append(np.abs(np.diff(x[:, keep], axis=0)) / scale[keep])
    return np.concatenate(parts, 1).mean(1) if parts else None


def check_frozen(
    problem: ProblemFactory,
    video: Mapping[str, Mapping[int, EpisodeFrames]],
    cols: Columns,
    fps: float,
    cfg: SanityConfig,
    grippers: set[tuple[str, int]],
) -> list[Any]:
    """``frozen_camera``: (near-)identical consecutive frames while the state moves, for at least
    ``frozen_s`` of moving steps (a robot at rest may well see a still picture)."""
    out = []
    need = max(2, math.ceil(cfg.frozen_s * fps - 1e-9))  # moving steps with an unchanged frame
    for key, eps in video.items():
        hits: dict[int, tuple[int, int, int]] = {}  # episode -> (first frame, last frame, moving steps)
        for e, fr in eps.items():
            if fr.frames is None or len(fr.frames) < need + 1:
                continue
            still = np.abs(np.diff(fr.frames, axis=0)).mean((1, 2)) < cfg.frozen_diff
            speed = _speed(cols, e, grippers)
            moving = np.ones(len(still), bool) if speed is None else speed[: len(still)] > 0.25
            start, best = None, (0, 0, 0)
            for t, s in enumerate([*still.tolist(), False]):
                if s and start is None:
                    start = t
                elif not s and start is not None:
                    n = int(moving[start:t].sum())
                    if n >= need and n > best[2]:
                        best = (start, t, n)
                    start = None
            if best[2]:
                hits[e] = best
        if hits:
            e0 = max(hits, key=lambda e: hits[e][2])
            a, b, n = hits[e0]
            longest = n / fps
            msg = (
                f"camera frames unchanged while the state moves for up to {longest:.2f} s (episode {e0}, "
                f"frames {a}-{b}; threshold {cfg.frozen_s} s of frames differing by < {cfg.frozen_diff}/255)"
            )
            out.append(
                problem("frozen_camera", key, tuple(sorted(hits)), msg, severity="warning", value=longest)
            )
    return out


def gripper_pairs(cols: Columns, emb: Any | None = None) -> list[tuple[str, int, str, int, float]]:
    """(action key, dim, state key, dim, correlation) for two-level commands and the state dim that
    follows them best (a gripper); names from info.json mentioning "grip" are preferred."""
    out = []
    for a in action_keys(cols.data):
        allv = np.concatenate(list(cols.data[a].values()))
        for d in range(allv.shape[1]):
            if not _binary(allv[:, d]):
                continue
            best: tuple[float, str, int] | None = None
            for s in state_keys(cols.data):
                names = cols.names.get(s, [])
                for j in range(next(iter(cols.data[s].values())).shape[1]):
                    xs, ys = [], []
                    for e, av in cols.data[a].items():
                        sv = cols.data[s].get(e)
                        if sv is not None and len(av) > 3:
                            xs.append(av[:-2, d])
                            ys.append(sv[2:, j])
                    if not xs:
                        continue
                    r2, _ = _r2(np.concatenate(xs), np.concatenate(ys))
                    bonus = 0.5 if j < len(names) and "grip" in str(names[j]).lower() else 0.0
                    if r2 >= 0.25 and (best is None or r2 + bonus > best[0]):
                        best = (r2 + bonus, s, j)
            if best is not None:
                out.append((a, d, best[1], best[2], best[0]))
    return out


def check_gripper_stuck(
    problem: ProblemFactory,
    cols: Columns,
    pairs: Sequence[tuple[str, int, str, int, float]],
    fps: float,
    cfg: SanityConfig,
) -> list[Any]:
    """``gripper_stuck``: the gripper command changes within an episode but the gripper state does not."""
    out = []
    for a, d, s, j, _ in pairs:
        allv = np.concatenate([v[:, j] for v in cols.data[s].values()])
        span = float(np.quantile(allv, 0.99) - np.quantile(allv, 0.01))
        if span <= 1e-12:
            continue  # constant over the whole dataset: validate's zero_variance
        stuck, worst = [], 1.0
        for e, av in cols.data[a].items():
            sv = cols.data[s].get(e)
            if sv is None:
                continue
            cmd = av[:, d]
            changes = np.flatnonzero(np.diff(cmd) != 0)
            changes = changes[changes < len(cmd) - 3]  # the state needs a few frames to follow
            if not len(changes):
                continue
            moved = float(np.ptp(sv[changes[0] :, j])) / span
            if moved < cfg.stuck_fraction:
                stuck.append(e)
                worst = min(worst, moved)
        if stuck:
            msg = (
                f"gripper state {s}[{j}] moved {100 * worst:.1f}% of its range ({span:.4g}) while the "
                f"command {a}[{d}] changed (threshold {100 * cfg.stuck_fraction:.0f}%)"
            )
            out.append(
                problem("gripper_stuck", s, tuple(sorted(stuck)), msg, severity="warning", value=worst)
            )
    return out


def action_fits(
    cols: Columns, emb: Any | None, grippers: set[tuple[str, int]], cfg: SanityConfig
) -> dict[tuple[str, int, str, int], dict[int, Fit]]:
    fits: dict[tuple[str, int, str, int], dict[int, Fit]] = {}
    for a, d, s, j in _pairs(cols, emb):
        if (a, d) in grippers:
            continue
        per = {}
        for e, av in cols.data[a].items():
            sv = cols.data[s].get(e)
            if sv is not None and len(av) >= 4:
                per[e] = fit_action(av[:, d], sv[:, j], cfg.fit_r2)
        fits[(a, d, s, j)] = per
    return fits


def check_action_frames(
    problem: ProblemFactory,
    fits: Mapping[tuple[str, int, str, int], Mapping[int, Fit]],
    emb: Any | None,
) -> list[Any]:
    """``action_units`` and ``action_frame`` (warnings): actions that follow the state in another unit
    (an absolute target x57.3 the state: degrees beside radians) or another frame (absolute in some
    dims or episodes, relative in the others; relative where the embodiment expects absolute)."""
    out = []
    by_key: dict[str, dict[int, dict[int, Fit]]] = {}
    for (a, d, _s, _j), per in fits.items():
        by_key.setdefault(a, {})[d] = dict(per)
    declared_rel = {
        (vk.key, vk.start + i)
        for vk in (emb.action_keys() if emb is not None else ())
        if vk.relative_to
        for i in range(vk.dim)
    }
    for a, dims in by_key.items():
        # units: absolute dims whose slope is far from 1
        scaled: dict[int, list[int]] = {}
        slopes: dict[int, float] = {}
        for d, per in dims.items():
            ks = [f.slope for f in per.values() if f.mode == "absolute"]
            for e, f in per.items():
                if f.mode == "absolute" and f.slope != 0 and abs(math.log(abs(f.slope))) > math.log(2):
                    scaled.setdefault(d, []).append(e)
            if ks:
                slopes[d] = float(np.median(ks))
        if scaled:
            d0 = max(scaled, key=lambda d: len(scaled[d]))
            k = slopes.get(d0, 0.0)
            hint = (
                " (degrees beside radians?)"
                if k and abs(abs(1 / k) - 57.2958) < 6 or abs(abs(k) - 57.2958) < 6
                else ""
            )
            msg = (
                f"dims {sorted(scaled)} are absolute targets of the state but 1 action unit moves the state "
                f"{k:.4g} units{hint}"
            )
            eps = sorted({e for v in scaled.values() for e in v})
            out.append(problem("action_units", a, tuple(eps), msg, severity="warning", value=k))
        # frames: modes per dim and episode
        modes = {d: {e: f.mode for e, f in per.items() if f.mode != "unknown"} for d, per in dims.items()}
        overall = {d: _majority(m.values()) for d, m in modes.items() if m}
        odd_eps = sorted({e for d, m in modes.items() for e, mo in m.items() if mo != overall[d]})
        if odd_eps:
            d0 = next(d for d, m in modes.items() if any(mo != overall[d] for mo in m.values()))
            msg = (
                f"dim {d0} follows the state as {overall[d0]} targets in most episodes and differently in "
                f"these ({sum(1 for mo in modes[d0].values() if mo != overall[d0])} of {len(modes[d0])})"
            )
            share = len(odd_eps) / max(1, len({e for m in modes.values() for e in m}))
            out.append(problem("action_frame", a, tuple(odd_eps), msg, severity="warning", value=share))
        kinds = {mo: sorted(d for d, o in overall.items() if o == mo) for mo in set(overall.values())}
        if len(kinds) > 1:
            every = sorted({e for m in modes.values() for e in m})
            desc = "; ".join(f"dims {v} {k}" for k, v in sorted(kinds.items()))
            msg = f"absolute beside relative in one action: {desc} (s_t+1 vs s_t+1 - s_t fits)"
            out.append(problem("action_frame", a, tuple(every), msg, severity="warning"))
        wrong = sorted(d for d, o in overall.items() if o == "relative" and (a, d) in declared_rel)
        if wrong:
            eps = sorted({e for d in wrong for e, mo in modes[d].items() if mo == "relative"})
            msg = (
                f"dims {wrong} look relative (they follow the state's change) but the embodiment subtracts "
                "the state from them (relative_to): it expects absolute targets"
            )
            out.append(problem("action_frame", a, tuple(eps), msg, severity="warning"))
    return out


def check_rotation_units(problem: ProblemFactory, cols: Columns, emb: Any | None) -> list[Any]:
    """``action_units`` / ``state_units``: a declared axis-angle or Euler rotation with values beyond
    2 pi (degrees where the embodiment reads radians)."""
    if emb is None:
        return []
    out = []
    for group, keys in (("state", emb.state_keys()), ("action", emb.action_keys())):
        for vk in keys:
            if vk.rotation not in ("axis_angle", "euler_xyz") or vk.key not in cols.data:
                continue
            lo = vk.start + vk.rot_start
            bad, worst = [], 0.0
            for e, x in cols.data[vk.key].items():
                m = float(np.abs(x[:, lo : lo + 3]).max()) if len(x) else 0.0
                if m > 2 * math.pi + 0.1:
                    bad.append(e)
                    worst = max(worst, m)
            if bad:
                msg = (
                    f"{vk.rotation} dims {lo}-{lo + 2} reach {worst:.1f}, beyond 2 pi: degrees where "
                    "radians are read?"
                )
                out.append(
                    problem(
                        f"{group}_units", vk.key, tuple(sorted(bad)), msg, severity="warning", value=worst
                    )
                )
    return out


def _majority(values: Iterable[str]) -> str:
    vals = list(values)
    return max(sorted(set(vals)), key=vals.count)


def command_motion(
    cols: Columns, ep: int, fits: Mapping[tuple[str, int, str, int], Mapping[int, Fit]]
) -> np.ndarray | None:
    """What the actions ask to move at each step (T-1,): |a_t - s_t| for absolute dims, |a_t| for
    relative ones, each scaled by its spread; None where no action dim follows the state."""
    parts = []
    for (a, d, s, j), per in fits.items():
        f = per.get(ep)
        mode = _majority([x.mode for x in per.values() if x.mode != "unknown"] or ["unknown"])
        if mode == "unknown" or f is None:
            continue
        av, sv = cols.data[a][ep][:, d], cols.data[s][ep][:, j]
        if mode == "absolute":
            x = np.abs(av[:-1] - sv[:-1])
        else:
            x = np.abs(av[:-1])
        allx = np.concatenate(
            [
                np.abs(cols.data[a][e][:-1, d] - (cols.data[s][e][:-1, j] if mode == "absolute" else 0))
                for e in per
            ]
        )
        scale = float(allx.std()) or 1.0
        parts.append(x / scale)
    return np.stack(parts, 1).mean(1) if parts else None


def estimate_lag(motions: Sequence[tuple[np.ndarray, np.ndarray]], max_lag: int) -> tuple[int, float]:
    """The lag L (frames) maximizing the correlation of image motion m[t + L] with command c[t],
    pooled over episodes (each z-scored on its own); returns (L, correlation at L)."""
    best = (0, -1.0)
    for lag in range(-max_lag, max_lag + 1):
        xs, ys = [], []
        for m, c in motions:
            n = min(len(m), len(c))
            if abs(lag) >= n - 2:
                continue  # an episode shorter than the lag says nothing about it
            m, c = m[:n], c[:n]
            if lag >= 0:
                x, y = m[lag:], c[: n - lag]
            else:
                x, y = m[: n + lag], c[-lag:]
            if len(x) > 2:
                xs.append(x)
                ys.append(y)
        if not xs:
            continue
        x, y = np.concatenate(xs), np.concatenate(ys)
        if x.std() <= 1e-9 or y.std() <= 1e-9:
            continue
        r = float(np.corrcoef(x, y)[0, 1])
        if r > best[1]:
            best = (lag, r)
    return best


def check_lag(
    problem: ProblemFactory,
    video: Mapping[str, Mapping[int, EpisodeFrames]],
    cols: Columns,
    fits: Mapping[tuple[str, int, str, int], Mapping[int, Fit]],
    fps: float,
    cfg: SanityConfig,
    grippers: set[tuple[str, int]],
) -> list[Any]:
    """``camera_lag``: the image moves a while after the commands ask for motion (frame t's change,
    I_t+1 - I_t, should follow command t). A correlation of at least ``lag_min_corr`` (0.6) is
    asked for: the MuJoCo expert's wrist camera, rendered in sync, peaks at 0.5 s with r = 0.52
    (its picture changes most when the gripper closes, after the arm has stopped); the test scene's
    0.3 s lag peaks at r = 0.65."""
    out = []
    max_lag = max(1, round(cfg.max_lag_s * fps))
    for key, eps in video.items():
        pairs, eps_used = [], []
        for e, fr in eps.items():
            if fr.frames is None or len(fr.frames) < 4:
                continue
            c = command_motion(cols, e, fits)
            if c is None:
                c = _speed(cols, e, grippers)
            if c is None:
                continue
            m = np.abs(np.diff(fr.frames, axis=0)).mean((1, 2))
            pairs.append((_z(m), _z(c)))
            eps_used.append(e)
        allm = np.concatenate([p[0] for p in pairs]) if pairs else np.zeros(0)
        if sum(len(p[0]) for p in pairs) < 3 * max_lag + 10 or not np.abs(allm).sum():
            continue  # too little, or an image that never changes its rate of change
        lag, r = estimate_lag(pairs, max_lag)
        if r >= cfg.lag_min_corr and lag / fps >= cfg.lag_s - 1e-9:
            msg = (
                f"image motion follows the commanded motion {lag / fps:.2f} s late ({lag} frames at {fps:g} fps, "
                f"correlation {r:.2f}; threshold {cfg.lag_s} s): frames are stamped late"
            )
            out.append(
                problem("camera_lag", key, tuple(sorted(eps_used)), msg, severity="warning", value=lag / fps)
            )
    return out


def _z(x: np.ndarray) -> np.ndarray:
    sd = float(x.std())
    return (x - x.mean()) / sd if sd > 1e-9 else np.zeros_like(x)


_WORD = re.compile(r"[^\W\d_]+")
_PLACEHOLDERS = {
    "task", "default", "default task", "none", "null", "nan", "n/a", "na", "todo", "tbd", "instruction",
    "no instruction", "test", "demo", "example", "placeholder", "lorem ipsum", "do something", "do the task",
    "unknown", "episode",
}  # fmt: skip


def instruction_issue(text: str) -> str | None:
    """Why an instruction cannot describe a task (None when it can)."""
    t = " ".join(str(text).split())
    if not t:
        return None  # validate's missing_task
    words = [w.lower() for w in _WORD.findall(t)]
    if not words:
        return "no words"
    if re.fullmatch(r"[<{\[].*[>}\]]", t) or "{" in t and "}" in t:
        return "an unfilled template"
    if " ".join(words) in _PLACEHOLDERS:
        return "a placeholder"
    if len(words) == 1:
        return "one word"
    for n in range(1, len(words) // 2 + 1):  # a phrase repeated: "do it do it do it"
        if len(words) % n == 0 and words == words[:n] * (len(words) // n):
            return f"the phrase {' '.join(words[:n])!r} repeated {len(words) // n} times"
    if len(set(words)) == 1:
        return "one word repeated"
    return None


def check_instructions(problem: ProblemFactory, episode_tasks: Mapping[int, Sequence[str]]) -> list[Any]:
    """``instruction`` (a warning): instructions of no words, one token, or repeated boilerplate."""
    bad: dict[str, list[int]] = {}
    why: dict[str, str] = {}
    for e, names in episode_tasks.items():
        for n in names:
            w = instruction_issue(n)
            if w:
                bad.setdefault(str(n), []).append(int(e))
                why[str(n)] = w
    out = []
    for text, eps in bad.items():
        msg = f"instruction {text!r} cannot describe a task ({why[text]})"
        out.append(problem("instruction", "tasks", tuple(sorted(eps)), msg, severity="warning"))
    return out
