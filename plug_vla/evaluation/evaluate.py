"""Closed-loop evaluation in any registered simulator: records, videos, success tables.

An *actor* turns an observation into one raw action: the trained policy (its chunks executed as
``ChunkExecution`` says: replanning every k steps, temporal ensembling or real-time chunking), the
simulator's scripted expert, or a zero-action baseline. Conditions used
as controls (blanked cameras, another instruction) are actors too, so every number is produced by
the same loop on the same seeds.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from plug_vla.core.config import bind
from plug_vla.core.registry import SIMS
from plug_vla.heads.chunking import ChunkExecution
from plug_vla.sims.base import SimEnv, StepInfo

log = logging.getLogger(__name__)


@dataclass
class EpisodeRecord:
    seed: int
    task: int
    instruction: str
    actor: str
    success: bool
    steps: int
    time_to_success_s: float | None
    wall_s: float
    interventions: int = 0
    subtasks: dict[str, bool] = field(default_factory=dict)
    video: str | None = None
    policy_instruction: str | None = None
    job: int = -1
    init_state: int | None = None  # official episode index (LIBERO) when the sim has one
    suite: str | None = None  # the sim's task suite (LIBERO), for per-suite tables
    subtask_steps: dict[str, int] = field(default_factory=dict)  # first step each subtask held
    # why the episode stopped: "success", "wrong_object" (the sim ended it: another object lifted),
    # "timeout" (the sim's own step cap), "env_done" (the sim ended it, no reason given),
    # "step_cap" (the runner's max_steps ran out first), "invalid_chunk" (the policy predicted a chunk
    # holding NaN / Inf: stopped before any of it was sent) or "safety_stop" (an actor's action was not
    # finite: the runner refused to send it and stopped the robot)
    ended: str = ""
    chunks: int = 0  # chunks the policy predicted in this episode
    invalid_chunks: int = (
        0  # of those, chunks the head flagged invalid (a FAST sequence that does not decode)
    )


def write_mp4(frames: Sequence[np.ndarray], path: Path, fps: float) -> Path:
    """H.264 mp4 through PyAV (ships with lerobot's dataset extra)."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    h2, w2 = h - h % 2, w - w % 2
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=max(1, round(fps)))
        stream.width, stream.height, stream.pix_fmt = w2, h2, "yuv420p"
        stream.options = {"crf": "23", "preset": "veryfast"}
        for f in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(f[:h2, :w2, :3]), format="rgb24")
            for pkt in stream.encode(frame):
                out.mux(pkt)
        for pkt in stream.encode():
            out.mux(pkt)
    return path


# -- actors --------------------------------------------------------------------------------------


class Actor:
    name = "actor"
    stop: str | None = None  # set by an actor that must not go on: the episode ends with this reason

    def reset(self, env: SimEnv) -> None:
        pass

    def act(self, env: SimEnv, obs: dict[str, Any]) -> np.ndarray:
        raise NotImplementedError

    interventions = 0


class ExpertActor(Actor):
    name = "expert"

    def reset(self, env: SimEnv) -> None:
        self.expert = env.expert()
        self.expert.reset(env)

    def act(self, env: SimEnv, obs: dict[str, Any]) -> np.ndarray:
        return np.asarray(self.expert.act(env), dtype=np.float32)


class ZeroActor(Actor):
    name = "zero"

    def __init__(self, dim: int, fill: dict[int, float] | None = None) -> None:
        self.dim, self.fill = dim, fill or {}

    def act(self, env: SimEnv, obs: dict[str, Any]) -> np.ndarray:
        a = np.zeros(self.dim, dtype=np.float32)
        for i, v in self.fill.items():
            a[i] = v
        return a


class PolicyActor(Actor):
    """Runs a VLAPolicy through a ``ChunkExecutor``: replan every k, temporal ensembling or RTC.

    ``chunking`` is the typed option (an int is ``replan`` every that many actions, None the whole
    chunk). The executor works on raw actions in the dataset layout, so ensembling averages what
    the robot would be sent (componentwise: fine for positions and joints, an approximation for a
    quaternion). For RTC the old chunk's unexecuted actions go back to model space against the
    CURRENT state before they are inpainted, so relative actions stay relative to the state the new
    chunk is predicted from. ``chunks`` / ``invalid_chunks`` count predictions and those the head
    flagged invalid (``ActionChunk.valid``; a FAST head then returns its fallback).

    ``blank_cameras`` zeroes every image the policy sees; ``instruction_for`` maps the episode's
    instruction to the one the policy is told (the "other instruction" control).
    """

    def __init__(
        self,
        policy: Any,
        chunking: ChunkExecution | int | None = None,
        blank_cameras: bool = False,
        instruction_for: Callable[[SimEnv], str] | None = None,
        name: str = "policy",
        *,
        replan_every: int | None = None,
    ) -> None:
        self.policy = policy
        if chunking is None:  # the older keyword: replanning every replan_every actions
            chunking = replan_every
        if not isinstance(chunking, ChunkExecution):
            chunking = ChunkExecution(execute=chunking or None)
        self.chunking = chunking
        self.horizon = int(policy.head.horizon)
        self.in_process = hasattr(policy, "predict_chunk") and hasattr(policy, "embodiment")
        if chunking.mode == "rtc" and not self.in_process:
            raise ValueError(
                "chunking.mode=rtc inpaints the previous chunk inside the head: it needs the policy "
                "in this process (not --server); use replan or ensemble with a server"
            )
        self.replan_every = chunking.steps(self.horizon)
        self.executor = chunking.executor(self._predict, self.horizon)
        self.blank = blank_cameras
        self.instruction_for = instruction_for
        self.name = name
        self.told = ""
        self.chunks = self.invalid_chunks = 0

    def reset(self, env: SimEnv) -> None:
        self.executor.reset()
        self.chunks = self.invalid_chunks = 0
        self.stop = None
        reset_head = getattr(self.policy.head, "reset", None)
        if callable(reset_head):  # a FAST head's held fallback action belongs to one episode
            reset_head()
        self.told = self.instruction_for(env) if self.instruction_for else env.instruction

    def _predict(self, obs: dict[str, Any], prefix: Any, weights: Any) -> Any:
        import torch

        seen = dict(obs)
        if self.blank:
            for c in self.policy.embodiment.cameras():
                if c.key in seen:
                    seen[c.key] = np.zeros_like(seen[c.key])
        self.chunks += 1
        if not self.in_process:  # a RemotePolicy: raw actions only
            raw = self.policy.predict_action(seen, self.told)
            return self._checked(torch.as_tensor(np.asarray(raw, dtype=np.float32))[None], None)
        emb = self.policy.embodiment
        state_raw = {k.key: np.asarray(seen[k.key])[None] for k in emb.state_keys() if k.key in seen}
        kw: dict[str, Any] = {}
        if prefix is not None:
            kw = {"prefix_actions": self._to_model(prefix, state_raw), "prefix_weights": weights}
        was_training = self.policy.training
        if was_training:
            self.policy.eval()
        chunk = self.policy.predict_chunk(emb.encode_env(seen, self.told), **kw)
        if was_training:
            self.policy.train()
        return self._checked(torch.as_tensor(emb.decode(chunk, state_raw), dtype=torch.float32), chunk.valid)

    def _checked(self, raw: Any, valid: Any) -> Any:
        """Count the chunks the head flagged invalid (a FAST fallback) or that hold NaN / Inf (each
        once); a non-finite chunk also stops the episode (``invalid_chunk``): none of it is sent."""
        import torch

        bad = ~torch.isfinite(raw).flatten(1).all(1)
        if bool(bad.any()):
            self.stop = "invalid_chunk"
        if valid is not None:
            bad = bad | ~valid.bool().cpu()
        self.invalid_chunks += int(bad.sum())
        return raw

    def _to_model(self, raw: Any, state_raw: dict[str, np.ndarray]) -> Any:
        """Raw actions (1, H, raw_dim) in decode's layout -> the head's normalized model space."""
        import torch

        emb = self.policy.embodiment
        per_key: dict[str, Any] = {}
        i = 0
        for vk in emb.action_keys():
            width = vk.start + vk.dim
            cur = per_key.get(vk.key)
            if cur is None:
                cur = torch.zeros(*raw.shape[:-1], width)
            elif cur.shape[-1] < width:
                cur = torch.nn.functional.pad(cur, (0, width - cur.shape[-1]))
            cur[..., vk.start : vk.start + vk.dim] = raw[..., i : i + vk.dim].float().cpu()
            per_key[vk.key] = cur
            i += vk.dim
        states = {k: torch.as_tensor(v).float() for k, v in state_raw.items()}
        need = {vk.relative_to for vk in emb.action_keys() if vk.relative_to} - set(states)
        if need & set(emb.derived_keys()):  # actions relative to a derived state (an FK pose)
            states = {k: torch.as_tensor(v).float() for k, v in emb.derive(states).items()}
        return emb.normalize_actions(per_key, states)

    def act(self, env: SimEnv, obs: dict[str, Any]) -> np.ndarray:
        action = np.asarray(self.executor(obs)[0].numpy(), dtype=np.float32)
        # the data's convention -> the simulator's command (libero_franka: StarVLA's 1/0 gripper binarized)
        to_command = getattr(getattr(self.policy, "embodiment", None), "to_command", None)
        return action if to_command is None else np.asarray(to_command(action), dtype=np.float32)


def other_instruction(env: SimEnv) -> str:
    """The scene's other instruction (the next task index, cyclically)."""
    tasks = env.tasks()
    i = [t.index for t in tasks].index(env.task.index)  # task indices need not be 0..n-1
    return tasks[(i + 1) % len(tasks)].instruction


# -- the loop --------------------------------------------------------------------------------------


def run_episode(
    env: SimEnv,
    actor: Actor,
    seed: int,
    task: int | None,
    video_path: Path | None = None,
    max_steps: int | None = None,
    init_state: Any = None,
) -> EpisodeRecord:
    """One closed-loop episode.

    ``subtasks`` records whether each subtask was ever reached (a grasp counts even after the
    object is released onto its target) and ``subtask_steps`` the first step it held.
    ``interventions`` adds the actor's safety-filter corrections to the ones the simulator's own
    action filter reports (``StepInfo.extra["intervention"]``).
    """
    t0 = time.perf_counter()
    obs = env.reset(seed=seed, task=task, init_state=init_state)
    actor.reset(env)
    limit = max_steps or env.task.max_steps
    frames = [env.render()] if video_path is not None else []
    success, steps, tts, info = False, 0, None, None
    reached: dict[str, bool] = {name: False for name in env.task.subtasks}
    first: dict[str, int] = {}
    env_interventions = 0
    stopped: str | None = None
    for steps in range(1, limit + 1):
        action = actor.act(env, obs)
        if actor.stop or not np.isfinite(action).all():  # never send NaN / Inf: stop the robot instead
            stopped, steps = actor.stop or "safety_stop", steps - 1
            break
        obs, info = env.step(action)
        if video_path is not None:
            frames.append(env.render())
        for name, ok in info.subtask_progress.items():
            reached[name] = reached.get(name, False) or bool(ok)
            if ok and name not in first:
                first[name] = steps
        env_interventions += int(bool(info.extra.get("intervention", False)))
        if info.success and tts is None:
            tts = steps / env.fps
        if info.success:
            success = True
        if info.done:
            break
    episode = getattr(env, "episode", None)
    rec = EpisodeRecord(
        seed=seed,
        task=env.task.index,
        instruction=env.instruction,
        actor=actor.name,
        success=bool(success),
        steps=steps,
        time_to_success_s=tts,
        wall_s=time.perf_counter() - t0,
        interventions=int(getattr(actor, "interventions", 0)) + env_interventions,
        subtasks=reached,
        policy_instruction=getattr(actor, "told", None) or None,
        init_state=int(episode) if isinstance(episode, int) and episode >= 0 else None,
        suite=getattr(env, "suite_name", None),
        subtask_steps=first,
        ended=end_reason(success, info, stopped),
        chunks=int(getattr(actor, "chunks", 0)),
        invalid_chunks=int(getattr(actor, "invalid_chunks", 0)),
    )
    if video_path is not None and frames:
        write_mp4(frames, video_path, env.fps)
        rec.video = str(video_path)
    return rec


def end_reason(success: bool, info: StepInfo | None, stopped: str | None = None) -> str:
    """Why an episode stopped, from its last ``StepInfo`` or the runner's own stop (see
    ``EpisodeRecord.ended``)."""
    if success:
        return "success"
    if stopped:
        return stopped
    if info is None or not info.done:
        return "step_cap"
    if info.extra.get("wrong_object"):
        return "wrong_object"
    if info.extra.get("timeout"):
        return "timeout"
    return "env_done"


def make_sim(node: dict[str, Any]) -> SimEnv:
    node = dict(node)
    name = node.pop("name")
    cls = SIMS.get(name)
    return cls(bind(cls.Config, node, where="sim"))


def sim_suites(node: dict[str, Any]) -> list[dict[str, Any]]:
    """One sim config per suite of ``sim.suite`` (a list, or a group such as LIBERO's ``libero_all``).

    Only sims whose class offers ``expand_suites`` take several; the others get their node back."""
    expand = getattr(SIMS.get(node["name"]), "expand_suites", None)
    if expand is None or node.get("suite") is None:
        return [dict(node)]
    return [{**node, "suite": suite} for suite in expand(node["suite"])]


def checkpoint_label(path: str | Path | None) -> str:
    """The name a policy's results are filed under (``<out>/<suite>/<label>/``): a policy directory's
    or checkpoint's own name (``policy``, ``step0010000``), a weights file's stem, lerobot's
    ``checkpoints/<step>/pretrained_model`` its step."""
    if path is None or not str(path).strip():
        return "no_policy"
    p = Path(str(path).rstrip("/"))
    if p.suffix in (".ckpt", ".safetensors", ".pt", ".pth"):
        return p.stem
    if p.name == "pretrained_model" and p.parent.name:
        return p.parent.name
    return p.name or "policy"


def default_out_dir(policy_path: str | Path | None, sim: str) -> Path:
    """``<run>/eval/<sim>`` for a run's policy or checkpoint, ``outputs/eval/<sim>`` without one."""
    if policy_path is None:
        return Path("outputs") / "eval" / sim
    p = Path(str(policy_path).rstrip("/"))
    if p.name == "pretrained_model":  # lerobot: <run>/checkpoints/<step>/pretrained_model
        p = p.parent
    run = p.parent.parent if p.parent.name == "checkpoints" else p.parent
    return run / "eval" / sim


def results_dir(out: Path, suite: str | None, label: str) -> Path:
    """Where one command's records go: ``<out>/<suite>/<label>`` for suite sims (LIBERO), so a second
    suite or checkpoint never overwrites the first; ``<out>`` itself for sims without suites."""
    return out / suite / label if suite else out


def eval_episodes(given: Any, recipe_eval: dict[str, Any], sim: str) -> tuple[int, str]:
    """Episodes (per task where the sim has official episodes) and where the number came from:
    ``episodes=``, else the recipe's ``eval.episodes``, else the sim's protocol (LIBERO: 50), else 10."""
    if given is not None:
        return int(given), "episodes="
    if recipe_eval.get("episodes"):
        return int(recipe_eval["episodes"]), "the recipe's eval.episodes"
    default = getattr(SIMS.get(sim), "default_episodes", None)
    if default:
        return int(default), f"the {sim} protocol"
    return 10, "the default"


def plan_jobs(
    tasks: Sequence[int],
    actors: Sequence[str],
    episodes: int,
    out: Path,
    *,
    per_task: bool,
    seed0: int = 1_000_000,
    only_task: int | None = None,
    n_video: int = 0,
) -> list[Job]:
    """The episodes of one evaluation. ``per_task`` (LIBERO's protocol): ``episodes`` official episodes
    of every task, episode ``i`` from init state ``i``, task-major (one env build per task); otherwise
    ``episodes`` per actor, cycling through the tasks. The first ``n_video`` get an mp4 under ``out``."""
    jobs = []
    if per_task:
        for task in [int(only_task)] if only_task is not None else tasks:
            for actor in actors:
                for i in range(episodes):
                    vid = str(out / f"{actor}_task{task}_ep{i:03d}.mp4") if i < n_video else None
                    jobs.append(Job(seed=seed0 + i, task=task, actor=actor, video=vid, init_state=i))
        return jobs
    for actor in actors:
        for i in range(episodes):
            task = int(only_task) if only_task is not None else tasks[i % len(tasks)]
            vid = str(out / f"{actor}_ep{i:03d}.mp4") if i < n_video else None
            jobs.append(Job(seed=seed0 + i, task=task, actor=actor, video=vid))
    return jobs


@dataclass
class Job:
    seed: int
    task: int | None
    actor: str  # "policy" | "blank" | "other_instruction" | "expert" | "zero"
    video: str | None = None
    index: int = -1
    init_state: Any = None  # passed to env.reset (LIBERO: an official episode index)


def build_actor(kind: str, policy: Any, env: SimEnv, chunking: ChunkExecution | int | None) -> Actor:
    if kind == "expert":
        return ExpertActor()
    if kind == "zero":
        from plug_vla.core.registry import EMBODIMENTS

        emb = EMBODIMENTS.get(env.embodiment)
        # the simulator's own no-op wins (LIBERO's keeps the gripper open: [0]*6 + [-1])
        fill = getattr(env, "zero_action_fill", None) or getattr(emb, "zero_action_fill", None)
        return ZeroActor(int(getattr(emb, "zero_action_dim", 0)) or _raw_action_dim(env), fill)
    if policy is None:
        raise ValueError(f"actor {kind!r} needs a policy")
    if kind == "policy":
        return PolicyActor(policy, chunking)
    if kind == "blank":
        return PolicyActor(policy, chunking, blank_cameras=True, name="blank")
    if kind == "other_instruction":
        return PolicyActor(policy, chunking, instruction_for=other_instruction, name="other_instruction")
    raise ValueError(f"unknown actor {kind!r}")


def _raw_action_dim(env: SimEnv) -> int:
    return int(env.lerobot_features()["action"]["shape"][0])


def _run_jobs(
    policy: Any,
    sim_node: dict[str, Any],
    jobs: list[Job],
    chunking: ChunkExecution | int | None,
    progress: Callable[[EpisodeRecord], None] | None = None,
) -> list[EpisodeRecord]:
    env = make_sim(sim_node)
    if getattr(env, "open_loop_chunks", False):  # the sim's client protocol runs every chunk whole
        chunking = None
    out = []
    try:
        for j in jobs:
            actor = build_actor(j.actor, policy, env, chunking)
            video = Path(j.video) if j.video else None
            rec = run_episode(env, actor, j.seed, j.task, video, init_state=j.init_state)
            rec.job = j.index
            out.append(rec)
            if progress:
                progress(rec)
    finally:
        env.close()
    return out


def _worker(
    args: tuple[str | None, dict, list[Job], ChunkExecution | int | None, Any],
) -> list[EpisodeRecord]:
    policy_dir, sim_node, jobs, chunking, queue = args
    import torch

    torch.set_num_threads(1)
    policy = None
    if policy_dir is not None:
        from plug_vla.evaluation.lerobot_policy import load_eval_policy

        policy = load_eval_policy(policy_dir)  # a plug_vla or a lerobot policy directory
    return _run_jobs(policy, sim_node, jobs, chunking, progress=queue.put if queue is not None else None)


def run_jobs(
    jobs: list[Job],
    sim_node: dict[str, Any],
    policy: Any = None,
    policy_dir: str | Path | None = None,
    workers: int = 0,
    replan_every: int | None = None,
    desc: str = "eval",
    show_progress: bool = True,
    chunking: ChunkExecution | None = None,
) -> list[EpisodeRecord]:
    """Run episodes in-process (workers=0) or in worker processes that load the policy directory.

    ``chunking`` says how the policy's chunks are executed; without it, ``replan_every`` actions of
    each chunk run before the next prediction (None: the whole chunk)."""
    plan: ChunkExecution | int | None = chunking if chunking is not None else replan_every
    from tqdm import tqdm

    for i, j in enumerate(jobs):
        j.index = i
    bar = tqdm(total=len(jobs), desc=desc, disable=not show_progress, dynamic_ncols=True)

    def tick(rec: EpisodeRecord) -> None:
        bar.set_postfix_str(f"{rec.actor} ok={rec.success}", refresh=False)  # one redraw per episode
        bar.update(1)

    try:
        if workers <= 0 or len(jobs) <= 1:
            return _run_jobs(policy, sim_node, jobs, plan, tick)
        if policy is not None and policy_dir is None:
            raise ValueError("worker processes load the policy from its directory: pass policy_dir")
        ctx = mp.get_context("spawn")
        manager = ctx.Manager()
        queue = manager.Queue()
        shards = [jobs[i::workers] for i in range(workers)]
        args = [
            (None if policy_dir is None else str(policy_dir), sim_node, s, plan, queue) for s in shards if s
        ]
        with ctx.Pool(len(args)) as pool:
            res = pool.map_async(_worker, args)
            done = 0
            while done < len(jobs):
                try:
                    tick(queue.get(timeout=1.0))
                    done += 1
                except Exception:
                    if res.ready():
                        break
            results = res.get()
        manager.shutdown()
        return sorted((r for shard in results for r in shard), key=lambda r: r.job)
    finally:
        bar.close()


# -- reporting ------------------------------------------------------------------------------------


def success_table(records: Iterable[EpisodeRecord]) -> dict[str, dict[str, Any]]:
    """actor -> {n, success, per_instruction: {instruction: rate}}."""
    by_actor: dict[str, list[EpisodeRecord]] = defaultdict(list)
    for r in records:
        by_actor[r.actor].append(r)
    table = {}
    for actor, recs in by_actor.items():
        per: dict[str, list[bool]] = defaultdict(list)
        for r in recs:
            per[r.instruction].append(r.success)
        table[actor] = {
            "n": len(recs),
            "success": float(np.mean([r.success for r in recs])) if recs else 0.0,
            "per_instruction": {k: float(np.mean(v)) for k, v in sorted(per.items())},
            "per_instruction_n": {k: len(v) for k, v in sorted(per.items())},
            "ended": dict(sorted(Counter(r.ended for r in recs if r.ended).items())),
            "chunks": int(sum(r.chunks for r in recs)),
            "invalid_chunks": int(sum(r.invalid_chunks for r in recs)),
        }
    return table


def format_table(table: dict[str, dict[str, Any]], labels: dict[str, str] | None = None) -> str:
    labels = labels or {}
    lines = [f"{'actor':<44} {'episodes':>8} {'success':>8}"]
    for actor, row in table.items():
        lines.append(f"{labels.get(actor, actor):<44} {row['n']:>8} {100 * row['success']:>7.1f}%")
        for instr, rate in row["per_instruction"].items():
            lines.append(f"  {instr[:42]:<42} {row['per_instruction_n'][instr]:>8} {100 * rate:>7.1f}%")
        if row.get("ended"):
            lines.append("  ended: " + ", ".join(f"{k} {v}" for k, v in row["ended"].items()))
        if row.get("invalid_chunks"):
            lines.append(f"  invalid chunks (head fallback): {row['invalid_chunks']} of {row['chunks']}")
    return "\n".join(lines)


def suite_table(records: Iterable[EpisodeRecord]) -> dict[str, dict[str, dict[str, Any]]]:
    """actor -> suite -> {n, success, tasks: {task index: {instruction, n, success, subtasks}}}.

    The suite row averages over its episodes (equal episodes per task make it the mean of the
    task rates, the number LIBERO papers report). ``subtasks`` holds each subtask's reach rate.
    """
    grouped: dict[str, dict[str, dict[int, list[EpisodeRecord]]]] = defaultdict(
        lambda: defaultdict(lambda: defaultdict(list))
    )
    for r in records:
        grouped[r.actor][r.suite or "-"][r.task].append(r)
    table: dict[str, dict[str, dict[str, Any]]] = {}
    for actor, suites in grouped.items():
        table[actor] = {}
        for suite, tasks in suites.items():
            rows, every = {}, []
            for task, recs in sorted(tasks.items()):
                every += recs
                names = sorted({k for r in recs for k in r.subtasks})
                rows[str(task)] = {
                    "instruction": recs[0].instruction,
                    "n": len(recs),
                    "success": float(np.mean([r.success for r in recs])),
                    "subtasks": {k: float(np.mean([r.subtasks.get(k, False) for r in recs])) for k in names},
                }
            rate = float(np.mean([r.success for r in every]))
            table[actor][suite] = {"n": len(every), "success": rate, "tasks": rows}
    return table


def suite_mean(suites: dict[str, dict[str, Any]]) -> float:
    """The mean of the suites' success rates (LIBERO papers' "average" column: each suite weighs the same)."""
    return float(np.mean([row["success"] for row in suites.values()])) if suites else 0.0


def format_suite_table(table: dict[str, dict[str, dict[str, Any]]]) -> str:
    """Per-actor, per-suite and per-task success rows (``plug-vla eval`` prints this); with several
    suites, a ``mean`` row per actor averages the suite rates."""
    lines = [f"{'actor / suite / task':<60} {'episodes':>8} {'success':>8}"]
    for actor, suites in table.items():
        lines.append(actor)
        for suite, row in suites.items():
            lines.append(f"  {suite:<58} {row['n']:>8} {100 * row['success']:>7.1f}%")
            for task, t in row["tasks"].items():
                label = f"[{task}] {t['instruction']}"
                lines.append(f"    {label[:56]:<56} {t['n']:>8} {100 * t['success']:>7.1f}%")
        if len(suites) > 1:
            n = sum(row["n"] for row in suites.values())
            label = f"mean of {len(suites)} suites"
            lines.append(f"  {label:<58} {n:>8} {100 * suite_mean(suites):>7.1f}%")
    return "\n".join(lines)


def save_records(records: Iterable[EpisodeRecord], out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    ep_dir = out_dir / "episodes"
    ep_dir.mkdir(exist_ok=True)
    records = list(records)
    for r in records:
        (ep_dir / f"{r.actor}_task{r.task}_seed{r.seed}.json").write_text(json.dumps(asdict(r), indent=1))
    summary = {"table": success_table(records), "suites": suite_table(records), "n": len(records)}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return out_dir


def default_workers() -> int:
    return max(1, min(4, (os.cpu_count() or 1)))
