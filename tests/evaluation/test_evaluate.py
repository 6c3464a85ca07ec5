"""Planning an evaluation without building a simulator: suites, episodes, jobs, where results go, the table."""

from __future__ import annotations

from pathlib import Path

import pytest

from plug_vla.core.config import ConfigError
from plug_vla.evaluation.evaluate import (
    EpisodeRecord,
    checkpoint_label,
    default_out_dir,
    eval_episodes,
    format_suite_table,
    plan_jobs,
    results_dir,
    sim_suites,
    suite_table,
)

FOUR = ["libero_spatial", "libero_object", "libero_goal", "libero_10"]


def test_suites_expand_lists_groups_and_commas() -> None:
    from plug_vla.sims.libero import expand_suites

    assert expand_suites("libero_all") == FOUR  # the four suites LIBERO papers average
    assert expand_suites(["libero_goal", "libero_spatial"]) == ["libero_goal", "libero_spatial"]
    assert expand_suites("libero_goal,libero_90") == ["libero_goal", "libero_90"]
    assert expand_suites(["libero_goal", "libero_all"]) == ["libero_goal", "libero_spatial", "libero_object",
                                                           "libero_10"]  # fmt: skip
    with pytest.raises(ConfigError, match=r"sim.suite: 'libero_gaol' is not a LIBERO suite"):
        expand_suites(["libero_goal", "libero_gaol"])
    node = {"name": "libero", "suite": "libero_all", "task_ids": [0]}
    assert [n["suite"] for n in sim_suites(node)] == FOUR
    assert all(n["task_ids"] == [0] and n["name"] == "libero" for n in sim_suites(node))
    assert sim_suites({"name": "libero"}) == [{"name": "libero"}]  # the sim's own default suite
    assert sim_suites({"name": "mujoco", "image_size": 32}) == [{"name": "mujoco", "image_size": 32}]


def test_one_libero_env_refuses_a_group() -> None:
    from plug_vla.sims.libero import LiberoEnv, LiberoEnvConfig

    with pytest.raises(ConfigError, match="names several suites"):
        LiberoEnv(LiberoEnvConfig(suite="libero_all"))


def test_episodes_default_to_the_recipe_then_the_protocol() -> None:
    assert eval_episodes(None, {"episodes": 50}, "mujoco") == (50, "the recipe's eval.episodes")
    assert eval_episodes(None, {}, "libero") == (50, "the libero protocol")  # not 10
    assert eval_episodes(None, {}, "mujoco") == (10, "the default")
    assert eval_episodes(3, {"episodes": 50}, "libero") == (3, "episodes=")


def test_results_go_per_suite_and_checkpoint(tmp_path: Path) -> None:
    run = tmp_path / "runs" / "libero-er15_oft" / "2026-01-01_00-00-00"
    assert checkpoint_label(run / "policy") == "policy"
    assert checkpoint_label(run / "checkpoints" / "step0010000") == "step0010000"
    assert checkpoint_label(run / "checkpoints" / "last.ckpt") == "last"
    assert checkpoint_label(tmp_path / "lerobot" / "checkpoints" / "020000" / "pretrained_model") == "020000"
    assert checkpoint_label(None) == "no_policy"
    # a run's final policy and its checkpoints share the run's eval folder
    assert default_out_dir(run / "policy", "libero") == run / "eval" / "libero"
    assert default_out_dir(run / "checkpoints" / "step0010000", "libero") == run / "eval" / "libero"
    assert default_out_dir(None, "libero") == Path("outputs") / "eval" / "libero"
    out = run / "eval" / "libero"
    dirs = {results_dir(out, s, c) for s in ("libero_goal", "libero_10") for c in ("policy", "step0010000")}
    assert len(dirs) == 4 and out / "libero_10" / "step0010000" in dirs  # nothing overwrites anything
    assert results_dir(out, None, "policy") == out  # sims without suites: as before


def test_per_task_jobs_are_official_episodes_of_every_task(tmp_path: Path) -> None:
    jobs = plan_jobs([1, 8], ["policy", "zero"], 50, tmp_path, per_task=True, seed0=100, n_video=1)
    assert len(jobs) == 2 * 2 * 50
    assert [(j.task, j.actor) for j in jobs[::50]] == [(1, "policy"), (1, "zero"), (8, "policy"), (8, "zero")]
    assert [j.init_state for j in jobs[:50]] == list(range(50)) and jobs[49].seed == 149
    assert [j.video for j in jobs if j.video] == [str(tmp_path / f"{a}_task{t}_ep000.mp4")
                                                   for t in (1, 8) for a in ("policy", "zero")]  # fmt: skip
    cyc = plan_jobs([0, 1, 2], ["policy"], 4, tmp_path, per_task=False)
    assert [j.task for j in cyc] == [0, 1, 2, 0] and all(j.init_state is None for j in cyc)
    assert {j.task for j in plan_jobs([1, 8], ["policy"], 2, tmp_path, per_task=True, only_task=8)} == {8}


def _rec(suite: str, task: int, ok: bool, episode: int) -> EpisodeRecord:
    return EpisodeRecord(episode, task, f"task {task}", "policy", ok, 10, None, 0.1, suite=suite,
                         init_state=episode)  # fmt: skip


def test_table_has_a_row_per_suite_and_their_mean() -> None:
    recs = [_rec("libero_goal", 0, e < 3, e) for e in range(4)]  # 75%
    recs += [_rec("libero_10", t, t == 0 and e == 0, e) for t in (0, 1) for e in range(4)]  # 1 of 8: 12.5%
    lines = format_suite_table(suite_table(recs)).splitlines()
    rows = {
        ln.split()[0]: ln.split()[-2:] for ln in lines if ln.startswith("  ") and not ln.startswith("   ")
    }
    assert rows["libero_goal"] == ["4", "75.0%"] and rows["libero_10"] == ["8", "12.5%"]
    mean = next(ln for ln in lines if "mean of 2 suites" in ln).split()
    assert mean[-2:] == ["12", "43.8%"]  # (75 + 12.5) / 2, each suite weighing the same (pooled: 33.3%)
    one = format_suite_table(suite_table([r for r in recs if r.suite == "libero_goal"]))
    assert "mean of" not in one
