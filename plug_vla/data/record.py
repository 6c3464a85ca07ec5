"""Record a simulator's scripted expert into a genuine LeRobot v3.0 dataset (lerobot's own writer).

Generic over ``SimEnv``: the env supplies ``lerobot_features()``, observations in dataset keys and
an ``expert()``. Rollouts may run in worker processes; writing (parquet, video encoding, stats)
always happens in the calling process, in seed order, so the dataset does not depend on ``workers``.
Failed expert episodes are counted and, with ``only_success``, left out.

lerobot's writer keeps no per-episode seed, so beside ``meta/`` goes ``meta/plug_vla_episodes.json``
(``EPISODES_SIDECAR``): the simulator (registry name and config) and, per episode, the seed, task
index, instruction, recorded success and, where the expert perturbs what it executes (DART noise),
the executed actions. ``plug-vla replay`` resets the sim from it and replays the episode.
"""

from __future__ import annotations

import itertools
import json
import multiprocessing as mp
import pickle
import shutil
import time
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from plug_vla.core.config import to_dict
from plug_vla.sims.base import SimEnv

EPISODES_SIDECAR = "meta/plug_vla_episodes.json"  # relative to the dataset root
SIDECAR_FORMAT = 1


@dataclass
class Episode:
    """One expert rollout: frames hold the observation *before* each action, plus that action."""

    seed: int
    task_index: int
    instruction: str
    success: bool
    frames: list[dict[str, np.ndarray]]
    # what the env executed per frame when that differs from the recorded action (DART noise), else None
    executed: list[np.ndarray] | None = None
    init_episode: int | None = None  # a sim's own init-state index where it has one (LIBERO's episode)


@dataclass
class RecordReport:
    root: Path
    repo_id: str
    episodes_written: int
    episodes_tried: int
    frames: int
    seeds_written: list[int]
    seeds_failed: list[int]
    wall_s: float
    rollout_s: float  # summed time spent in rollouts (across workers)
    dataset_bytes: int
    vcodec: str
    per_task: dict[str, list[int]] = field(default_factory=dict)  # instruction -> [successes, tries]

    @property
    def expert_success_rate(self) -> float:
        return (self.episodes_tried - len(self.seeds_failed)) / max(1, self.episodes_tried)

    @property
    def seeds_used(self) -> list[int]:
        return sorted(self.seeds_written + self.seeds_failed)

    def __str__(self) -> str:
        return self.summary()

    def summary(self) -> str:
        tasks = ", ".join(f"{k!r} {s}/{n}" for k, (s, n) in sorted(self.per_task.items()))
        return (
            f"{self.episodes_written} episodes ({self.frames} frames) written to {self.root} in {self.wall_s:.1f} s; "
            f"expert success {self.expert_success_rate:.1%} over {self.episodes_tried} seeds ({tasks}); "
            f"{self.dataset_bytes / 1e6:.1f} MB, {self.vcodec}"
        )


def rollout_expert(env: SimEnv, seed: int, task: int | None = None) -> Episode:
    """Run the env's expert for one episode and keep every (observation, action) pair.

    An expert with a ``perturb(action)`` method gets the executed action from it (noise injection)
    while the recorded action stays the one it chose.
    """
    obs = env.reset(seed, task)
    expert = env.expert()
    expert.reset(env)
    perturb = getattr(expert, "perturb", None)
    frames: list[dict[str, np.ndarray]] = []
    executed: list[np.ndarray] = []
    success = False
    for _ in range(env.task.max_steps):
        action = np.asarray(expert.act(env), dtype=np.float32)
        frames.append({**env.dataset_frame(obs), "action": action})
        run = action if perturb is None else np.asarray(perturb(action), dtype=np.float32)
        executed.append(run)
        obs, info = env.step(run)
        success = info.success
        if info.done:
            break
    same = all(np.array_equal(f["action"], e) for f, e in zip(frames, executed, strict=True))
    init = getattr(env, "episode", None)
    return Episode(
        int(seed),
        env.task.index,
        env.instruction,
        bool(success),
        frames,
        executed=None if same else executed,
        init_episode=int(init) if isinstance(init, int | np.integer) else None,
    )


def sim_name(env: SimEnv) -> str | None:
    """The ``plug_vla.sims`` registry name of ``env``'s class (read from entry points, loading none)."""
    from plug_vla.core.registry import SIMS

    cls = type(env)
    value = f"{cls.__module__}:{cls.__qualname__}"
    for name in SIMS.names():
        try:
            if SIMS.entry(name).value == value:
                return name
        except Exception:  # a duplicate name: not ours to judge here
            continue
    return None


def sidecar_episode(ep: Episode, index: int) -> dict[str, object]:
    """One episode's entry of ``EPISODES_SIDECAR`` (floats of float32 actions survive JSON exactly)."""
    out: dict[str, object] = {
        "episode_index": index,
        "seed": ep.seed,
        "task_index": ep.task_index,
        "instruction": ep.instruction,
        "success": ep.success,
        "length": len(ep.frames),
    }
    if ep.init_episode is not None:
        out["init_episode"] = ep.init_episode
    if ep.executed is not None:
        out["executed_action"] = [[float(x) for x in a] for a in ep.executed]
    return out


def write_sidecar(root: Path, env: SimEnv, episodes: list[dict[str, object]]) -> Path:
    """Write ``EPISODES_SIDECAR``: enough to reset ``env`` to every written episode's start."""
    path = Path(root) / EPISODES_SIDECAR
    path.parent.mkdir(parents=True, exist_ok=True)
    cfg = getattr(env, "config", None)
    doc = {
        "format": SIDECAR_FORMAT,
        "writer": "plug_vla.data.record",
        "sim": {
            "name": sim_name(env),
            "class": f"{type(env).__module__}:{type(env).__qualname__}",
            "config": to_dict(cfg) if cfg is not None else {},
        },
        "episodes": episodes,
    }
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


# worker processes: one env each, built once by the initializer ---------------------------------
_WORKER_ENV: SimEnv | None = None


def _init_worker(env_factory: Callable[[], SimEnv]) -> None:
    global _WORKER_ENV
    _WORKER_ENV = env_factory()


def _worker_rollout(seed: int, task: int | None) -> tuple[Episode, float]:
    assert _WORKER_ENV is not None, "worker initializer did not run"
    t0 = time.perf_counter()
    ep = rollout_expert(_WORKER_ENV, seed, task)
    return ep, time.perf_counter() - t0


def _jobs(seeds: Iterable[int], tasks: Sequence[int] | None) -> Iterator[tuple[int, int | None]]:
    for k, seed in enumerate(seeds):
        yield int(seed), (None if not tasks else int(tasks[k % len(tasks)]))


def _episodes(
    env: SimEnv,
    env_factory: Callable[[], SimEnv],
    jobs: Iterator[tuple[int, int | None]],
    workers: int,
    timing: list[float],
) -> Iterator[Episode]:
    """Rollouts in seed order, in this process or in a spawn pool with a bounded queue of jobs."""
    if workers > 1:
        try:
            pickle.dumps(env_factory)
        except (pickle.PicklingError, AttributeError, TypeError) as e:
            warnings.warn(
                f"record_dataset: env_factory does not pickle ({e}); rolling out in this process. "
                "Pass a class or functools.partial(make_sim, node) to use worker processes.",
                stacklevel=3,
            )
            workers = 1
    if workers <= 1:
        for seed, task in jobs:
            t0 = time.perf_counter()
            ep = rollout_expert(env, seed, task)
            timing.append(time.perf_counter() - t0)
            yield ep
        return
    # spawn, not fork: a forked GL / torch state is unsafe, and the factory must pickle anyway
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=_init_worker, initargs=(env_factory,)
    ) as pool:
        pending: deque[Future[tuple[Episode, float]]] = deque()
        for seed, task in itertools.islice(jobs, 2 * workers):
            pending.append(pool.submit(_worker_rollout, seed, task))
        try:
            while pending:
                ep, dt = pending.popleft().result()
                timing.append(dt)
                nxt = next(jobs, None)
                if nxt is not None:
                    pending.append(pool.submit(_worker_rollout, *nxt))
                yield ep
        finally:
            for f in pending:
                f.cancel()


def _dir_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def record_dataset(
    env_factory: Callable[[], SimEnv],
    root: str | Path,
    repo_id: str,
    episodes: int,
    seeds: Iterable[int],
    tasks: Sequence[int] | None = None,
    only_success: bool = True,
    vcodec: str = "h264",
    crf: int = 23,
    pix_fmt: str = "yuv444p",
    workers: int = 1,
    progress: bool = True,
    overwrite: bool = False,
) -> RecordReport:
    """Write ``episodes`` expert episodes of ``env_factory()`` as a LeRobot dataset at ``root``.

    seeds: tried in order until ``episodes`` are written (or the seeds run out); each seed fixes
    the scene. tasks: task indices cycled over the seeds; None lets the env pick per seed.
    vcodec / crf / pix_fmt: lerobot's video encoder settings. yuv444p keeps full colour resolution:
    with 4:2:0 the few-pixel cubes of 96 px frames bleed (mean error 2.6 vs 0.8 grey levels).
    workers > 1 runs rollouts in that many spawned processes; the factory must then pickle (a
    class, or functools.partial of one) and a calling script needs an ``if __name__ == "__main__"``
    guard. Fewer episodes than asked (seeds ran out) warn and show in the report.
    """
    import av.logging
    from datasets.utils.logging import disable_progress_bar
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm.auto import tqdm

    # lerobot hands libav its default logger, which prints encoder statistics for every video, and
    # HF datasets draws a "Map" bar per episode: keep the output to our own progress bar
    av.logging.set_libav_level(av.logging.WARNING)
    disable_progress_bar()

    t_start = time.perf_counter()
    root = Path(root)
    if root.exists():
        if not overwrite:
            raise FileExistsError(f"{root} exists; pass overwrite=True to replace it")
        shutil.rmtree(root)
    env = env_factory()
    try:
        features = env.lerobot_features()
        max_len = max(t.max_steps for t in env.tasks())
        preset = "ultrafast" if vcodec in ("h264", "hevc") else None
        encoder = RGBEncoderConfig(vcodec=vcodec, pix_fmt=pix_fmt, crf=crf, preset=preset)
        ds = LeRobotDataset.create(
            repo_id,
            fps=int(env.fps),
            features=features,
            root=root,
            robot_type=env.embodiment,
            use_videos=True,
            rgb_encoder=encoder,
            # encode in threads while frames arrive (no PNG round trip); the queue holds a whole
            # episode so lerobot never drops a frame for back-pressure
            streaming_encoding=True,
            encoder_queue_maxsize=max_len + 8,
            encoder_threads=1,
        )
        keys = list(features)
        report = RecordReport(root, repo_id, 0, 0, 0, [], [], 0.0, 0.0, 0, encoder.vcodec)
        sidecar: list[dict[str, object]] = []  # EPISODES_SIDECAR's entries, in episode order
        timing: list[float] = []
        bar = tqdm(total=episodes, desc=f"record {repo_id}", unit="ep", disable=not progress)
        stream = _episodes(env, env_factory, _jobs(seeds, tasks), workers, timing)
        try:
            for ep in stream:
                report.episodes_tried += 1
                tally = report.per_task.setdefault(ep.instruction, [0, 0])
                tally[1] += 1
                if ep.success:
                    tally[0] += 1
                else:
                    report.seeds_failed.append(ep.seed)
                if ep.success or not only_success:
                    for fr in ep.frames:
                        ds.add_frame({**{k: fr[k] for k in keys}, "task": ep.instruction})
                    ds.save_episode()
                    sidecar.append(sidecar_episode(ep, report.episodes_written))
                    report.seeds_written.append(ep.seed)
                    report.episodes_written += 1
                    report.frames += len(ep.frames)
                    bar.update(1)
                bar.set_postfix(failed=len(report.seeds_failed))
                if report.episodes_written >= episodes:
                    break
        finally:
            stream.close()
            bar.close()
            ds.finalize()
            write_sidecar(root, env, sidecar)
    finally:
        env.close()
    if report.episodes_written < episodes:
        warnings.warn(
            f"record_dataset: wrote {report.episodes_written} of {episodes} episodes "
            f"({len(report.seeds_failed)} of {report.episodes_tried} seeds failed)",
            stacklevel=2,
        )
    report.rollout_s = float(sum(timing))
    report.wall_s = time.perf_counter() - t_start
    report.dataset_bytes = _dir_bytes(root)
    return report
