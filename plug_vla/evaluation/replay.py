"""``plug-vla replay``: a recorded episode's actions played back in the simulator the data came from.

The second source document's checklist says "replay ground-truth actions before blaming the
policy": if the recorded actions do not reproduce the recorded states and outcome, no policy trained
on them can. The recorder (``plug_vla.data.record``) writes ``meta/plug_vla_episodes.json`` beside
lerobot's metadata: the simulator's registry name and config and, per episode, the seed, task,
recorded success and (where the expert executed noisier actions than it recorded, DART) the executed
actions. Replay resets the sim to that seed and task, steps through the actions open loop and
compares each observation's state with the recorded ``observation.state`` of the same frame
(the state *before* that frame's action, as the recorder stores it).

``actions="executed"`` (default) plays what the env executed, so a deterministic simulator (MuJoCo)
reproduces the recorded states to float precision; ``actions="dataset"`` plays the ``action`` column
a policy learns from (differs from the executed one by the recorder's noise, if any).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from plug_vla.core.config import ConfigError
from plug_vla.data.record import EPISODES_SIDECAR

DEFAULT_TOL = 1e-3  # max |replayed - recorded| per state value counted as "no divergence"
RERECORD = (
    "re-record it with plug_vla's recorder (plug-vla demo, scripts/record_expert_dataset.py or "
    "plug_vla.data.record.record_dataset), which writes the seed and task of every episode"
)


@dataclass
class ReplayReport:
    """What one replay found; ``divergence[t]`` compares the state before action ``t``."""

    dataset: str
    episode: int
    sim: str
    seed: int
    task_index: int
    instruction: str
    actions: str  # "executed" | "dataset" | "given"
    steps: int
    recorded_success: bool | None
    replay_success: bool
    success_step: int | None  # first step (1-based, after that many actions) the sim reported success
    tolerance: float
    divergence: list[float] = field(default_factory=list)  # per step: max |replayed - recorded| state
    per_dim_max: dict[str, float] = field(default_factory=dict)
    first_divergent_step: int | None = None
    video: str | None = None

    @property
    def max_divergence(self) -> float:
        return max(self.divergence, default=0.0)

    @property
    def success_reproduced(self) -> bool:
        return self.recorded_success is None or self.replay_success == self.recorded_success

    @property
    def reproduced(self) -> bool:
        return self.success_reproduced and self.first_divergent_step is None

    def to_json(self) -> dict[str, Any]:
        return {
            **asdict(self),
            "max_divergence": self.max_divergence,
            "success_reproduced": self.success_reproduced,
            "reproduced": self.reproduced,
        }

    def summary(self) -> str:
        rec = (
            "unknown"
            if self.recorded_success is None
            else ("success" if self.recorded_success else "failure")
        )
        rep = "success" if self.replay_success else "failure"
        at = f" at step {self.success_step}" if self.success_step is not None else ""
        worst = max(self.per_dim_max.items(), key=lambda kv: kv[1], default=("-", 0.0))
        lines = [
            f"episode {self.episode} of {self.dataset}: sim {self.sim}, seed {self.seed}, task "
            f"{self.task_index} ({self.instruction!r}), {self.steps} {self.actions} actions",
            f"recorded outcome: {rec}; replay: {rep}{at}"
            + ("" if self.success_reproduced else "  <- DOES NOT REPRODUCE"),
            f"state divergence: max {self.max_divergence:.3g} (worst dimension {worst[0]}: {worst[1]:.3g}); "
            + (
                f"first step over {self.tolerance:g}: {self.first_divergent_step}"
                if self.first_divergent_step is not None
                else f"every step within {self.tolerance:g}"
            ),
        ]
        if self.video:
            lines.append(f"video: {self.video}")
        lines.append("REPRODUCED" if self.reproduced else "NOT REPRODUCED")
        return "\n".join(lines)


def read_sidecar(root: str | Path) -> dict[str, Any]:
    """The recorder's ``meta/plug_vla_episodes.json``; a clear error when the dataset has none."""
    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    path = root / EPISODES_SIDECAR
    if not path.is_file():
        raise ConfigError(
            f"replay: {root} has no {EPISODES_SIDECAR}, so the seed and task each episode started from "
            f"are unknown (lerobot's writer keeps neither; a dataset from a real robot cannot be replayed "
            f"in a simulator); {RERECORD}"
        )
    return json.loads(path.read_text())


def recorded_episode(root: str | Path, episode: int) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(states (T, S), actions (T, A), state names) of ``episode``, read from the data parquet files."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    total = int(info.get("total_episodes", 0))
    if not 0 <= episode < total:
        raise ConfigError(
            f"replay: --episode {episode} out of range: {root} holds episodes 0..{total - 1} ({total})"
        )
    cols = ["episode_index", "frame_index", "observation.state", "action"]
    tables = []
    for f in sorted((root / "data").glob("*/*.parquet")):
        t = pq.read_table(f, columns=cols)
        tables.append(t.filter(pc.equal(t["episode_index"], episode)))
    rows = [r for t in tables for r in t.to_pylist()]
    if not rows:
        raise ConfigError(f"replay: {root} lists episode {episode} but its data files hold no frame of it")
    rows.sort(key=lambda r: r["frame_index"])
    states = np.asarray([r["observation.state"] for r in rows], dtype=np.float32)
    actions = np.asarray([r["action"] for r in rows], dtype=np.float32)
    names = (info.get("features", {}).get("observation.state", {}) or {}).get("names") or []
    if isinstance(names, dict):  # lerobot's older {"motors": [...]} form
        names = next(iter(names.values()), [])
    names = (
        [str(n) for n in names]
        if len(names) == states.shape[1]
        else [f"state[{i}]" for i in range(states.shape[1])]
    )
    return states, actions, names


def sim_node_for(sidecar: dict[str, Any], overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The sim config the data was recorded with, ``overrides`` (``sim=`` and sim keys) on top."""
    rec = dict(sidecar.get("sim") or {})
    overrides = dict(overrides or {})
    name = overrides.pop("sim", None) or overrides.pop("name", None)
    recorded = rec.get("name")
    if name is None:
        name = recorded
    if name is None:
        raise ConfigError(
            f"replay: the dataset was recorded with {rec.get('class', 'an unregistered sim class')}, which is "
            "not a registered sim; pass sim=<name> (see plug-vla list sims)"
        )
    if recorded is not None and name != recorded:
        raise ConfigError(
            f"replay: sim={name}, but the dataset was recorded in sim {recorded!r}; its actions only "
            f"mean something there (drop sim= or pass sim={recorded})"
        )
    return {
        **dict(rec.get("config") or {}),
        **{k.removeprefix("sim."): v for k, v in overrides.items()},
        "name": name,
    }


def replay_episode(
    root: str | Path,
    episode: int,
    sim_overrides: dict[str, Any] | None = None,
    *,
    actions: str | np.ndarray = "executed",
    seed: int | None = None,
    tolerance: float = DEFAULT_TOL,
    video: str | Path | None = None,
) -> ReplayReport:
    """Replay ``episode`` of the dataset at ``root`` in its simulator; see the module docstring.

    actions: "executed" (the recorder's executed actions where it kept them, else the dataset's),
    "dataset" (the ``action`` column), or an array (T, A) to play instead (what-if checks).
    seed: reset with another seed than the recorded one (a deliberate mismatch, for checking).
    """
    from plug_vla.evaluation.evaluate import make_sim, write_mp4

    root = Path(root)
    sidecar = read_sidecar(root)
    states, dataset_actions, names = recorded_episode(root, episode)
    entries = {int(e["episode_index"]): e for e in sidecar.get("episodes", [])}
    if episode not in entries:
        raise ConfigError(
            f"replay: {EPISODES_SIDECAR} has no entry for episode {episode} (it lists "
            f"{len(entries)} episodes; episodes added by another writer cannot be replayed); {RERECORD}"
        )
    meta = entries[episode]
    if isinstance(actions, str):
        if actions not in ("executed", "dataset"):
            raise ConfigError(f"replay: actions={actions!r}; expected 'executed' or 'dataset'")
        kind = actions
        if actions == "executed" and meta.get("executed_action") is not None:
            plan = np.asarray(meta["executed_action"], dtype=np.float32)
        else:
            plan = dataset_actions
    else:
        kind, plan = "given", np.asarray(actions, dtype=np.float32)
    if len(plan) != len(states):
        raise ConfigError(f"replay: {len(plan)} actions for an episode of {len(states)} frames")
    node = sim_node_for(sidecar, sim_overrides)
    env = make_sim(node)
    reset_seed = int(meta["seed"]) if seed is None else int(seed)
    frames: list[np.ndarray] = []
    try:
        obs = env.reset(reset_seed, int(meta["task_index"]))
        if video is not None:
            frames.append(env.render())
        replayed = []
        success, success_step = False, None
        for t, a in enumerate(plan):
            replayed.append(np.asarray(env.dataset_frame(obs)["observation.state"], dtype=np.float32))
            obs, info = env.step(a)
            if video is not None:
                frames.append(env.render())
            if info.success and success_step is None:
                success, success_step = True, t + 1
        instruction = env.instruction
        if video is not None and frames:
            write_mp4(frames, Path(video), env.fps)
    finally:
        env.close()
    diff = np.abs(np.asarray(replayed) - states)
    per_step = diff.max(axis=1)
    over = np.flatnonzero(per_step > tolerance)
    rec_success = meta.get("success")
    return ReplayReport(
        dataset=str(root),
        episode=episode,
        sim=str(node["name"]),
        seed=reset_seed,
        task_index=int(meta["task_index"]),
        instruction=instruction,
        actions=kind,
        steps=len(plan),
        recorded_success=None if rec_success is None else bool(rec_success),
        replay_success=success,
        success_step=success_step,
        tolerance=float(tolerance),
        divergence=[float(x) for x in per_step],
        per_dim_max={n: float(v) for n, v in zip(names, diff.max(axis=0), strict=True)},
        first_divergent_step=int(over[0]) if len(over) else None,
        video=None if video is None else str(video),
    )


# -- CLI -------------------------------------------------------------------------------------------


def cmd_replay(args: argparse.Namespace) -> int:
    import yaml

    overrides: dict[str, Any] = {}
    for item in args.overrides:
        k, eq, v = item.partition("=")
        if not eq:
            raise ConfigError(
                f"replay: argument {item!r}: expected key=value (sim=<name> or a sim config key)"
            )
        overrides[k] = yaml.safe_load(v)
    rep = replay_episode(
        args.dataset,
        args.episode,
        overrides,
        actions=args.actions,
        seed=args.seed,
        tolerance=args.tol,
        video=args.video,
    )
    print("step  max|state - recorded|")
    for t, d in enumerate(rep.divergence):
        mark = "  <- over tolerance" if d > rep.tolerance else ""
        print(f"{t:>4}  {d:.3g}{mark}")
    print(rep.summary())
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rep.to_json(), indent=1) + "\n")
    return 0 if rep.reproduced else 1


def add_parser(sub: Any) -> None:
    s = sub.add_parser(
        "replay",
        help="replay a recorded episode's actions in its simulator: does the recorded outcome reproduce?",
        description="Reset the simulator a dataset was recorded in to an episode's seed and task (from "
        f"{EPISODES_SIDECAR}, which plug_vla's recorder writes), play the episode's actions open loop, "
        "and report the per-step divergence of the replayed state from the recorded observation.state "
        "and the replay's success against the recorded one. Exit status 0 when both reproduce, 1 when "
        "not, 2 on a bad input.",
        epilog="example: plug-vla replay runs/demo/dataset --episode 3 --video replay.mp4",
    )
    s.add_argument("dataset", help="a LeRobot dataset folder written by plug_vla's recorder")
    s.add_argument(
        "overrides",
        nargs="*",
        help="sim=<name> (default: the recorded one; another is refused) and sim config keys "
        "(e.g. max_target_step=0.05) on top of the recorded config",
    )
    s.add_argument("--episode", type=int, required=True, help="the episode index to replay")
    s.add_argument(
        "--actions",
        choices=("executed", "dataset"),
        default="executed",
        help="executed: what the env executed (the recorder keeps it where its expert added noise), "
        "dataset: the action column a policy learns (default %(default)s)",
    )
    s.add_argument("--seed", type=int, default=None, help="reset with this seed instead of the recorded one")
    s.add_argument(
        "--tol",
        type=float,
        default=DEFAULT_TOL,
        help="largest |replayed - recorded| state value still counted as reproduced (default %(default)s)",
    )
    s.add_argument("--video", default=None, metavar="PATH", help="write an mp4 of the replay")
    s.add_argument("--json", default=None, metavar="PATH", help="write the full report as JSON")
    s.set_defaults(fn=cmd_replay)
