"""LIBERO through the SimEnv contract: builds without the first-import prompt, official init states,
observations in libero_franka's keys, a scripted expert that succeeds and a no-op that does not.

Kept under about a minute on 2 cores: one env with cameras (one task), one without (two tasks).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from plug_vla.core.registry import EMBODIMENTS, SIMS
from plug_vla.evaluation.evaluate import build_actor, run_episode
from tests.conftest import run_cli

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("libero") is None, reason="libero not installed (.[sims])"
)

PLATE, STOVE = 8, 1  # libero_goal: "put the bowl on the plate", "put the bowl on the stove"


@pytest.fixture(scope="module")
def cam_env():
    from plug_vla.sims.libero import LiberoEnv, LiberoEnvConfig

    env = LiberoEnv(LiberoEnvConfig(suite="libero_goal", task_ids=[PLATE]))
    yield env
    env.close()


@pytest.fixture(scope="module")
def fast_env():
    from plug_vla.sims.libero import LiberoEnv, LiberoEnvConfig

    env = LiberoEnv(LiberoEnvConfig(suite="libero_goal", task_ids=[PLATE, STOVE], cameras=False))
    yield env
    env.close()


def test_builds_without_a_prompt_and_stdin_closed(tmp_path: Path) -> None:
    """A fresh PLUG_VLA_HOME (no LIBERO config yet) and no stdin: the config is written, no question asked."""
    code = (
        "from plug_vla.sims.libero import LiberoEnv, LiberoEnvConfig\n"
        "e = LiberoEnv(LiberoEnvConfig(suite='libero_spatial', task_ids=[0], cameras=False))\n"
        "o = e.reset(0, 0, 3)\n"
        "print('OK', e.episode, o['observation.state'].shape)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "LIBERO_CONFIG_PATH"}
    env["PLUG_VLA_HOME"] = str(tmp_path / "home")
    r = subprocess.run(
        [sys.executable, "-c", code],
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        env=env,
        timeout=240,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "OK 3 (8,)" in r.stdout
    assert "Do you want" not in r.stdout + r.stderr
    assert (tmp_path / "home" / "libero" / "config.yaml").is_file()


def test_registered_suite_and_tasks(cam_env) -> None:
    from plug_vla.sims.libero import LiberoEnv

    assert SIMS.get("libero") is LiberoEnv
    (spec,) = cam_env.tasks()
    assert spec.index == PLATE and spec.instruction == "put the bowl on the plate"
    assert spec.max_steps == 300  # libero_goal's cap (policy steps after the 10 settle steps)
    assert spec.subtasks == ("on(akita_black_bowl_1, plate_1)",)
    assert cam_env.init_states(PLATE).shape[0] == 50


def test_observations_match_libero_franka(cam_env) -> None:
    emb_cls = EMBODIMENTS.get(cam_env.embodiment)
    emb = emb_cls(emb_cls.Config())
    obs = cam_env.reset(0, PLATE, init_state=7)
    assert cam_env.episode == 7
    feats = cam_env.lerobot_features()
    assert set(obs) == set(feats) - {"action"} == set(emb.dataset_keys()) - {"action"}
    for cam in emb.cameras():
        c, h, w = cam.shape
        assert obs[cam.key].shape == (h, w, c) == feats[cam.key]["shape"] and obs[cam.key].dtype == np.uint8
        assert cam.flip  # the embodiment rotates simulator frames; the env emits them as rendered
    (state,) = emb.state_keys()
    s = obs[state.key]
    assert s.dtype == np.float32 and s.shape == (state.dim,) == feats[state.key]["shape"]
    raw = cam_env.raw_obs
    np.testing.assert_allclose(s[:3], raw["robot0_eef_pos"], atol=1e-6)
    np.testing.assert_allclose(s[6:], raw["robot0_gripper_qpos"], atol=1e-6)
    assert abs(np.linalg.norm(s[3:6]) - np.pi) < 0.2  # the hand points down: ~180 degrees about x
    assert sum(k.dim for k in emb.action_keys()) == feats["action"]["shape"][0] == 7
    assert cam_env.fps == emb.fps
    up = cam_env.dataset_frame(obs)  # datasets hold upright frames (dataset_upright: true)
    np.testing.assert_array_equal(up["observation.images.image"], obs["observation.images.image"][::-1, ::-1])
    assert cam_env.render().shape == (256, 256, 3)


def test_short_episode_through_the_contract(cam_env) -> None:
    obs0 = cam_env.reset(0, PLATE, init_state=0)
    again = cam_env.reset(5, PLATE, init_state=0)  # same official state, same settled observation
    np.testing.assert_allclose(obs0["observation.state"], again["observation.state"], atol=1e-6)
    action = np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0], dtype=np.float32)
    for t in range(1, 4):
        obs, info = cam_env.step(action)
        assert info.extra["step"] == t and not info.done and not info.success
        assert set(info.subtask_progress) == set(cam_env.task.subtasks)
    assert obs["observation.state"][0] > obs0["observation.state"][0]  # +x moved the hand forward
    _, info = cam_env.step(np.array([5.0, 0, 0, 0, 0, 0, -1.0]))
    assert info.extra["intervention"]  # clipped into the controller's range
    _, info = cam_env.step(np.array([np.nan, 0, 0, 0, 0, 0, -1.0]))
    assert info.extra["intervention"]
    with pytest.raises(ValueError, match="7-D"):
        cam_env.step(np.zeros(4))


@pytest.mark.parametrize(("task", "episodes"), [(PLATE, (0, 1)), (STOVE, (22,))])
def test_expert_succeeds_on_official_init_states(fast_env, task: int, episodes: tuple[int, ...]) -> None:
    for e in episodes:
        rec = run_episode(
            fast_env, build_actor("expert", None, fast_env, None), seed=e, task=task, init_state=e
        )
        assert rec.success, f"task {task} episode {e}: {rec}"
        assert rec.init_state == e and rec.suite == "libero_goal" and rec.steps < fast_env.task.max_steps
        assert all(rec.subtasks.values()) and rec.time_to_success_s == rec.steps / fast_env.fps


def test_zero_action_fails(fast_env) -> None:
    actor = build_actor("zero", None, fast_env, None)
    np.testing.assert_array_equal(actor.act(fast_env, {}), [0, 0, 0, 0, 0, 0, -1])  # LIBERO's no-op
    rec = run_episode(fast_env, actor, seed=0, task=PLATE, init_state=0)
    assert not rec.success and rec.steps == fast_env.task.max_steps and rec.interventions == 0


def test_cli_eval_prints_the_per_task_table(tmp_path: Path) -> None:
    """``plug-vla eval --no-policy sim=libero``: one official episode per actor, the per-task table."""
    r = run_cli(
        "eval", "--no-policy", "sim=libero", "suite=libero_goal", f"task_ids=[{PLATE}]", "episodes=1",
        "cameras=false", "video=0", f"out={tmp_path}", timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.splitlines()
    rows = [ln.split() for ln in lines if ln.strip().startswith(f"[{PLATE}] put the bowl on the plate")]
    assert [row[-2:] for row in rows] == [["1", "100.0%"], ["1", "0.0%"]], r.stdout  # expert, then zero
    where = tmp_path / "libero_goal" / "no_policy"  # <out>/<suite>/<checkpoint>
    summary = json.loads((where / "summary.json").read_text())
    assert summary["suites"]["expert"]["libero_goal"]["tasks"][str(PLATE)]["success"] == 1.0
    assert summary["suites"]["zero"]["libero_goal"]["success"] == 0.0
    recs = [json.loads(p.read_text()) for p in sorted((where / "episodes").glob("*.json"))]
    assert {(d["actor"], d["init_state"], d["suite"]) for d in recs} == {
        ("expert", 0, "libero_goal"),
        ("zero", 0, "libero_goal"),
    }
    zero = next(d for d in recs if d["actor"] == "zero")
    assert zero["steps"] == 300 and not zero["success"]  # libero_goal's cap, after the settle steps


def test_cli_eval_runs_several_suites_each_into_its_own_folder(tmp_path: Path, capsys) -> None:
    """``plug-vla eval <policy> sim=libero sim.suite=[libero_goal,libero_spatial]``: one task each, the
    recipe's eval.episodes (1) per task, results under ``<out>/<suite>/<checkpoint>/``, the mean printed."""
    import torch

    from plug_vla.cli.main import main
    from plug_vla.compose.build import build_policy
    from tests.serve.conftest import synthetic_stats

    torch.manual_seed(0)
    recipe = {
        "backbone": {"name": "timm", "preset": "tiny"},
        "head": {"name": "oft", "preset": "tiny", "horizon": 4},
        "embodiment": {
            "name": "libero_franka",
            "state_rotation_6d": False,  # raw axis-angle: the synthetic stats apply as they are
            "image_shapes": {"image": [3, 32, 32], "wrist_image": [3, 32, 32]},
        },
        "sim": {"name": "libero", "image_size": 32},
        "eval": {"episodes": 1},
    }
    policy_dir = build_policy(recipe, stats=synthetic_stats(8, 7)).save_policy_dir(
        tmp_path / "run" / "policy"
    )
    out = tmp_path / "eval"
    args = ["sim.suite=[libero_goal,libero_spatial]", "task_ids=[0]", "max_steps=1", "wait_steps=0"]
    assert main(["eval", str(policy_dir), "sim=libero", *args, "video=false", f"out={out}"]) == 0
    printed = capsys.readouterr().out
    assert "1 episodes per task (the recipe's eval.episodes)" in printed, printed
    rows = {ln.split()[0]: ln.split()[-2] for ln in printed.splitlines() if ln.startswith("  libero_")}
    assert rows == {"libero_goal": "1", "libero_spatial": "1"}, printed
    assert "mean of 2 suites" in printed
    for suite in ("libero_goal", "libero_spatial"):
        where = out / suite / "policy"
        summary = json.loads((where / "summary.json").read_text())
        assert list(summary["suites"]["policy"]) == [suite] and summary["n"] == 1
        (ep,) = [json.loads(p.read_text()) for p in (where / "episodes").glob("*.json")]
        assert ep["suite"] == suite and ep["steps"] == 1 and ep["init_state"] == 0
