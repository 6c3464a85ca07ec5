"""``plug-vla demo``: the README's main job, end to end on a 2-core CPU.

1. The MuJoCo pick task's scripted expert writes a LeRobot v3.0 dataset (lerobot's own writer).
2. The ``demo/pick`` recipe trains a timm + OFT policy on it (Lightning, CPU).
3. Closed-loop evaluation on held-out seeds (never used for data): the expert, the policy, and two
   controls scored against the episode's original goal: cameras blanked, and the other instruction.
4. A success table, a rollout video and a loss/success plot.
"""

from __future__ import annotations

import csv
import functools
import json
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DATA_SEED0 = 0
EVAL_SEED0 = 100_000  # held-out: recording uses seeds [0, episodes), evaluation seeds start here

LABELS = {
    "expert": "scripted expert",
    "policy": "trained policy",
    "blank": "control: cameras blanked",
    "other_instruction": "control: the scene's other instruction",
}


@dataclass
class DemoConfig:
    out: str = "outputs/demo"
    recipe: str = "demo/pick"
    # dataset episodes: 150 scenes x both instructions; the waypoint expert's episodes are ~12 steps
    # (3679 frames), recorded in ~45 s on 2 cores
    episodes: int = 300
    eval_episodes: int = 50
    # control steps per evaluation episode (the sim's max_steps for evaluation only; recording keeps
    # the recipe's, so the expert's demonstrations are never cut): None = the recipe's sim.max_steps
    eval_steps: int | None = None
    workers: int = 2
    overrides: list[str] = field(default_factory=list)
    reuse_dataset: bool = True
    # every scene is recorded once per instruction: with one instruction per scene a policy can
    # tell the goal from the cube layout it memorised and never learns to read the instruction
    # (measured: 14% held-out success, and the other-instruction control at the same 14%)
    paired_scenes: bool = True


def _log(msg: str) -> None:
    print(f"[demo] {msg}", flush=True)


def record(cfg: DemoConfig, sim_node: dict[str, Any]) -> Path:
    from plug_vla.data.record import record_dataset
    from plug_vla.evaluation.evaluate import make_sim

    root = Path(cfg.out) / "dataset"
    if cfg.reuse_dataset and (root / "meta" / "info.json").exists():
        info = json.loads((root / "meta" / "info.json").read_text())
        if info.get("total_episodes", 0) >= cfg.episodes:
            _log(f"reusing dataset {root} ({info['total_episodes']} episodes)")
            return root
    if root.exists():
        import shutil

        shutil.rmtree(root)
    env = make_sim(sim_node)
    n_tasks = len(env.tasks())
    env.close()
    seeds: Iterable[int] = range(DATA_SEED0, DATA_SEED0 + 10 * cfg.episodes)
    tasks: list[int] | None = None
    if cfg.paired_scenes and n_tasks > 1:
        seeds = [s for s in seeds for _ in range(n_tasks)]  # scene s once with each instruction
        tasks = list(range(n_tasks))
    _log(f"recording {cfg.episodes} expert episodes -> {root}")
    report = record_dataset(
        functools.partial(make_sim, sim_node),
        root=root,
        repo_id="local/demo_pick",
        episodes=cfg.episodes,
        seeds=seeds,
        tasks=tasks,
        workers=cfg.workers,
    )
    _log(f"dataset: {report}")
    return root


def plot(run_dir: Path, table: dict[str, Any], out: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = run_dir / "logs" / "metrics.csv"
    steps, losses = [], []
    if metrics.exists():
        with open(metrics) as f:
            for row in csv.DictReader(f):
                if row.get("train/loss"):
                    steps.append(int(row["step"]))
                    losses.append(float(row["train/loss"]))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    axes[0].plot(steps, losses)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].set_ylabel("train L1 loss (normalized)")
    axes[0].set_title("training loss")
    names = list(table)
    axes[1].bar(
        [LABELS.get(n, n).replace("control: ", "") for n in names], [100 * table[n]["success"] for n in names]
    )
    axes[1].set_ylabel("success %")
    axes[1].set_ylim(0, 100)
    axes[1].set_title("held-out closed-loop success")
    axes[1].tick_params(axis="x", rotation=20)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    from plug_vla.compose.recipes import compose_recipe, resolve
    from plug_vla.evaluation.evaluate import Job, format_table, run_jobs, save_records, success_table
    from plug_vla.heads.chunking import ChunkExecution
    from plug_vla.training.train import train

    t0 = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    run_dir = out / "run"
    base = compose_recipe(cfg.recipe, cfg.overrides)
    sim_node = resolve(base)["sim"]
    root = record(cfg, sim_node)
    t_data = time.perf_counter() - t0

    _log("training")
    if run_dir.exists():
        import shutil

        shutil.rmtree(run_dir)
    ov = [
        *cfg.overrides,
        f"++data.datasets=[{{root: '{root}', repo_id: local/demo_pick}}]",
        f"++run.dir='{run_dir}'",
    ]
    recipe = resolve(compose_recipe(cfg.recipe, ov))
    result = train(recipe)
    t_train = time.perf_counter() - t0 - t_data
    policy_dir = result["policy_dir"]

    from plug_vla.evaluation.evaluate import make_sim

    if cfg.eval_steps is not None:
        if cfg.eval_steps < 1:
            raise ValueError(f"--eval-steps: must be >= 1, got {cfg.eval_steps}")
        sim_node = {**sim_node, "max_steps": int(cfg.eval_steps)}
    env = make_sim(sim_node)
    n_tasks = len(env.tasks())
    env.close()
    seeds = [EVAL_SEED0 + i for i in range(cfg.eval_episodes)]
    jobs = []
    for actor in ("expert", "policy", "blank", "other_instruction"):
        for i, s in enumerate(seeds):
            video = str(out / f"rollout_{actor}.mp4") if i == 0 and actor in ("policy", "expert") else None
            jobs.append(Job(seed=s, task=i % n_tasks, actor=actor, video=video))
    _log(f"evaluating {len(seeds)} held-out seeds x 4 actors on {cfg.workers} workers")
    policy = None
    if cfg.workers <= 0 or len(jobs) <= 1:  # in this process: run_jobs gets the policy itself
        from plug_vla.compose.policy import VLAPolicy

        policy = VLAPolicy.from_dir(policy_dir)
    recs = run_jobs(
        jobs,
        sim_node,
        policy=policy,
        policy_dir=policy_dir,
        workers=cfg.workers,
        desc="demo eval",
        chunking=ChunkExecution.from_options(
            recipe.get("eval", {}).get("chunking"),
            recipe.get("eval", {}).get("replan_every"),
            "eval.chunking",
        ),
    )
    save_records(recs, out / "eval")
    table = success_table(recs)
    plot_path = plot(run_dir, table, out / "demo_plot.png")
    wall = time.perf_counter() - t0
    print()
    print(format_table(table, LABELS))
    print()
    rate = table["policy"]["success"]
    print(f"SUCCESS RATE (trained policy, {table['policy']['n']} held-out episodes): {100 * rate:.1f}%")
    print(f"video: {out / 'rollout_policy.mp4'}   plot: {plot_path}   policy: {policy_dir}")
    print(
        f"time: data {t_data:.0f}s, train {t_train:.0f}s, eval {wall - t_data - t_train:.0f}s, total {wall:.0f}s"
    )
    summary = {
        "success_rate": rate,
        "table": table,
        "policy_dir": policy_dir,
        "wall_s": wall,
        "data_s": t_data,
        "train_s": t_train,
        "seeds": seeds,
    }
    (out / "demo_summary.json").write_text(json.dumps(summary, indent=1))
    return summary
