"""ManiSkill 3 through the SimEnv contract: PickCube / StackCube episodes, observations in
maniskill_panda's keys (encoded by the embodiment), scripted experts that succeed, a no-op that
does not, a recorded dataset that validates, and ``plug-vla eval --no-policy``.

Skipped with the reason when SAPIEN finds no rendering device (Debian 12's Mesa 22 has none;
bookworm-backports' Mesa 25 works, see /work/shared/ENVIRONMENT.md).
"""

from __future__ import annotations

import functools
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from plug_vla.core.registry import EMBODIMENTS, SIMS
from plug_vla.evaluation.evaluate import build_actor, run_episode
from tests.conftest import run_cli


def _skip_reason() -> str | None:
    if importlib.util.find_spec("mani_skill") is None:
        return "mani_skill not installed (.[sims])"
    from plug_vla.sims.maniskill import rendering_available

    ok, why = rendering_available()
    return None if ok else f"SAPIEN cannot find a rendering device ({why}); install Mesa >= 25"


_REASON = _skip_reason()
pytestmark = [
    pytest.mark.skipif(_REASON is not None, reason=_REASON or ""),
    pytest.mark.filterwarnings("ignore::DeprecationWarning"),  # sapien's pinocchio wrapper, per step
]

PICK, STACK = 0, 1


@pytest.fixture(scope="module")
def env():
    from plug_vla.sims.maniskill import ManiSkillEnv, ManiSkillEnvConfig

    e = ManiSkillEnv(ManiSkillEnvConfig(tasks=["PickCube-v1", "StackCube-v1"], image_size=64, render_size=64))
    yield e
    e.close()


def test_registered_tasks(env) -> None:
    from plug_vla.sims.maniskill import ManiSkillEnv

    assert SIMS.get("maniskill") is ManiSkillEnv
    pick, stack = env.tasks()
    assert (pick.index, stack.index) == (PICK, STACK)
    assert pick.subtasks == ("grasp", "place") and stack.subtasks == ("grasp", "stack")
    assert pick.max_steps == stack.max_steps == 50  # ManiSkill's registered limit


def test_pickcube_episode_and_keys_match_maniskill_panda(env) -> None:
    emb_cls = EMBODIMENTS.get(env.embodiment)
    emb = emb_cls(emb_cls.Config(image_size=64))
    obs = env.reset(3, PICK)
    feats = env.lerobot_features()
    assert set(obs) == set(feats) - {"action"} == set(emb.dataset_keys()) - {"action"}
    (cam,) = emb.cameras()
    assert obs[cam.key].shape == (64, 64, 3) == feats[cam.key]["shape"] and obs[cam.key].dtype == np.uint8
    for vk in emb.state_keys():
        assert obs[vk.key].shape == (vk.dim,) == feats[vk.key]["shape"] and obs[vk.key].dtype == np.float32
    goal = obs["observation.environment_state"]
    np.testing.assert_allclose(goal, env.maniskill_env.goal_site.pose.p.numpy()[0], atol=1e-6)
    assert feats["action"]["shape"] == (emb.raw_action_dim,) and env.fps == emb.fps
    # the embodiment turns a raw observation into model inputs (stats: identity-like)
    stats = {
        k: {"mean": [0.0] * d, "std": [1.0] * d, "min": [-1.0] * d, "max": [1.0] * d}
        for k, d in (("observation.state", 16), ("action", 7))
    }
    emb.set_stats(stats)
    o = emb.encode_env(obs, env.instruction)
    assert o.images["base_camera"].shape == (1, 3, 64, 64) and o.state.shape == (1, 19)
    assert torch.equal(o.images["base_camera"][0].permute(1, 2, 0), torch.as_tensor(obs[cam.key]))
    again = env.reset(3, PICK)  # seeds fix the layout
    np.testing.assert_allclose(again["observation.environment_state"], goal)
    for _ in range(3):
        obs, info = env.step(np.zeros(7, dtype=np.float32))
        assert not info.done and set(info.subtask_progress) == {"grasp", "place"}
    _, info = env.step(np.full(7, 3.0, dtype=np.float32))
    assert info.extra["intervention"]
    assert env.render().shape == (64, 64, 3)


@pytest.mark.parametrize("task", [PICK, STACK])
def test_expert_succeeds(env, task: int) -> None:
    for seed in (11, 12, 13):
        rec = run_episode(env, build_actor("expert", None, env, None), seed=seed, task=task)
        assert rec.success, f"{env.tasks()[task].instruction} seed {seed}: {rec}"
        assert rec.subtasks["grasp"] and rec.suite == "maniskill"
    if task == STACK:  # the grasp stage comes before the stack stage
        assert rec.subtask_steps["grasp"] < rec.subtask_steps["stack"]


def test_zero_action_fails(env) -> None:
    actor = build_actor("zero", None, env, None)
    assert actor.act(env, {})[6] == 1.0  # gripper stays open
    rec = run_episode(env, actor, seed=11, task=STACK)
    assert not rec.success and rec.steps == 50


def test_recorded_dataset_validates(tmp_path: Path) -> None:
    from plug_vla.data.record import record_dataset
    from plug_vla.data.validate import validate
    from plug_vla.sims.maniskill import ManiSkillEnv, ManiSkillEnvConfig

    factory = functools.partial(ManiSkillEnv, ManiSkillEnvConfig(tasks=["PickCube-v1"], image_size=64))
    rep = record_dataset(
        factory, tmp_path / "ds", "plug_vla/ms_test", episodes=2, seeds=[0, 1], progress=False
    )
    assert rep.episodes_written == 2 and not rep.seeds_failed
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["fps"] == 20 and info["robot_type"] == "maniskill_panda"
    emb_cls = EMBODIMENTS.get("maniskill_panda")
    assert validate(tmp_path / "ds", embodiment=emb_cls(emb_cls.Config(image_size=64))) == []


def test_cli_eval_without_a_policy(tmp_path: Path) -> None:
    r = run_cli(
        "eval",
        "--no-policy",
        "sim=maniskill",
        "tasks=[PickCube-v1]",
        "cameras=false",
        "episodes=2",
        "video=0",
        f"out={tmp_path}",
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "maniskill" in r.stdout and "pick up the red cube" in r.stdout
    # a sim with a suite name files its records as LIBERO's do: <out>/<suite>/<checkpoint>
    where = tmp_path / "maniskill" / "no_policy"
    assert f"records and videos: {where}" in r.stdout
    summary = json.loads((where / "summary.json").read_text())
    assert summary["suites"]["expert"]["maniskill"]["success"] == 1.0
    assert summary["suites"]["zero"]["maniskill"]["success"] == 0.0
    assert len(list((where / "episodes").glob("*.json"))) == 4
