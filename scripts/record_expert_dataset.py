"""Record a simulator's scripted expert as a LeRobot dataset, N episodes per task.

    python scripts/record_expert_dataset.py --sim libero --root outputs/datasets/libero_goal_expert \
        --episodes-per-task 10 suite=libero_goal 'task_ids=[1,8]'
    python scripts/record_expert_dataset.py --sim maniskill --root outputs/datasets/maniskill_expert \
        --episodes-per-task 50 'tasks=[PickCube-v1,StackCube-v1]'

Trailing key=value pairs configure the sim (as in ``plug-vla eval``). Seeds run from ``--seed``
per task (LIBERO: seed i starts from official init state i); failed expert episodes are left out
and reported. Tasks are recorded one after another so LIBERO builds each task's env once.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys

import yaml

from plug_vla.data.record import record_dataset
from plug_vla.evaluation.evaluate import make_sim


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sim", required=True)
    p.add_argument("--root", required=True)
    p.add_argument(
        "--repo-id", default=None, help="dataset name in its metadata (default: plug_vla/<root name>)"
    )
    p.add_argument("--episodes-per-task", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("overrides", nargs="*", help="sim config key=value pairs")
    args = p.parse_args(argv)
    node = {"name": args.sim}
    for item in args.overrides:
        k, _, v = item.partition("=")
        node[k.removeprefix("sim.")] = yaml.safe_load(v)
    env = make_sim(node)
    tasks = [t.index for t in env.tasks()]
    env.close()
    seeds = [args.seed + i for _ in tasks for i in range(args.episodes_per_task)]
    per_seed_task = [t for t in tasks for _ in range(args.episodes_per_task)]
    repo_id = args.repo_id or f"plug_vla/{args.root.rstrip('/').split('/')[-1]}"
    report = record_dataset(
        functools.partial(make_sim, node),
        args.root,
        repo_id,
        episodes=len(seeds),
        seeds=seeds,
        tasks=per_seed_task,
        workers=args.workers,
        overwrite=args.overwrite,
    )
    print(report.summary())
    print(
        json.dumps(
            {
                "seeds_failed": report.seeds_failed,
                "per_task": report.per_task,
                "frames": report.frames,
                "rollout_s": round(report.rollout_s, 1),
                "wall_s": round(report.wall_s, 1),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
