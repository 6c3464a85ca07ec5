"""The MuJoCo demo task: a reliable expert, seed determinism, no object info in the state, and a
success check that only counts the named cube."""

from __future__ import annotations

import numpy as np
import pytest

from plug_vla.core.registry import EMBODIMENTS, SIMS
from plug_vla.sims.mujoco.env import MujocoPickEnv, MujocoPickEnvConfig
from plug_vla.sims.mujoco.expert import ExpertStyle, PickExpert

SMALL = MujocoPickEnvConfig(image_size=32, render_size=64)  # success does not depend on image size


@pytest.fixture(scope="module")
def env() -> MujocoPickEnv:
    e = MujocoPickEnv(SMALL)
    yield e
    e.close()


def run(env: MujocoPickEnv, seed: int, task: int | None = None, expert: PickExpert | None = None):
    obs = env.reset(seed, task)
    ex = expert or env.expert()
    ex.reset(env)
    info = None
    for _ in range(env.task.max_steps):
        obs, info = env.step(ex.act(env))
        if info.done:
            break
    return obs, info


def test_registered_and_consistent_with_its_embodiment() -> None:
    assert SIMS.get("mujoco") is MujocoPickEnv
    env = MujocoPickEnv(SMALL)
    emb = EMBODIMENTS.get(env.embodiment)(EMBODIMENTS.get(env.embodiment).Config(image_size=32))
    obs = env.reset(0)
    feats = env.lerobot_features()
    assert set(obs) == set(feats) - {"action"}
    for cam in emb.cameras():
        assert obs[cam.key].shape == feats[cam.key]["shape"] == (32, 32, 3)
        assert obs[cam.key].dtype == np.uint8
        assert (cam.shape[1], cam.shape[2], cam.shape[0]) == feats[cam.key]["shape"]
    (state,) = emb.state_keys()
    (action,) = emb.action_keys()
    assert obs["observation.state"].dtype == np.float32
    assert obs["observation.state"].shape == feats[state.key]["shape"] == (state.dim,)
    assert feats[action.key]["shape"] == (action.dim,) and len(feats[action.key]["names"]) == action.dim
    assert env.fps == emb.fps == 10
    assert env.render().shape == (64, 64, 3)
    env.close()


@pytest.mark.parametrize("mode", ["recorded", "interpolated"])
@pytest.mark.parametrize("task", [0, 1])
def test_expert_succeeds_on_every_instruction(env: MujocoPickEnv, task: int, mode: str) -> None:
    """``recorded``: ``env.expert()`` as the demo records it (waypoints + DART noise on the executed
    target); ``interpolated``: the smooth-path expert."""
    seeds = range(100, 130)
    wins = []
    for s in seeds:
        ex = env.expert() if mode == "recorded" else PickExpert(waypoints=False)
        env.reset(s, task)
        ex.reset(env)
        info = None
        for _ in range(env.task.max_steps):
            _, info = env.step(ex.perturb(ex.act(env)))
            if info.done:
                break
        wins.append(info.success)
    assert np.mean(wins) >= 0.95, f"{env.tasks()[task].instruction}: {sum(wins)}/{len(wins)}"


def test_waypoint_expert_commands_the_named_cube() -> None:
    """The recorded (default) expert: until the gripper closes, every action's xy is the named
    cube's xy plus the episode's small grasp offset, from the very first step; the interpolating
    expert starts from the gripper instead."""
    env = MujocoPickEnv(SMALL)
    assert isinstance(env.expert(), PickExpert) and env.expert().waypoints
    for seed in (3, 4):
        env.reset(seed)
        cube = env.object_pos(env.target_index)[:2]
        ex = env.expert()
        ex.reset(env)
        off = ex.style.grasp_offset[:2]
        first, closed = True, False
        for _ in range(env.task.max_steps):
            a = ex.act(env)
            if a[3] < 0:
                closed = True
                break
            assert np.allclose(a[:2], cube + off, atol=1e-6)
            if first:
                smooth = PickExpert(waypoints=False)
                smooth.reset(env)
                assert (
                    np.linalg.norm(smooth.act(env)[:2] - env.eef_pos()[:2])
                    <= smooth.style.travel_speed + 1e-6
                )
                first = False
            env.step(a)
        assert closed, f"seed {seed}: the expert never closed the gripper"
    env.close()


def test_tasks_are_distinct_and_chosen_per_seed(env: MujocoPickEnv) -> None:
    instr = [t.instruction for t in env.tasks()]
    assert instr == ["pick up the red cube", "pick up the blue cube"]
    assert [(env.reset(s), env.task.index)[1] for s in range(4)] == [env.task_for_seed(s) for s in range(4)]
    assert {env.task_for_seed(s) for s in range(4)} == {0, 1}
    env.reset(3, task=0)
    assert env.instruction == instr[0]
    # the layout depends on the seed only, so both instructions can be asked of the same scene
    a = [env.object_pos(i) for i in range(2)]
    env.reset(3, task=1)
    assert np.allclose(a, [env.object_pos(i) for i in range(2)])


def test_reset_is_deterministic_and_seeds_differ(env: MujocoPickEnv) -> None:
    o1, o2 = env.reset(7), None
    p1 = [env.object_pos(i) for i in range(2)]
    o2 = env.reset(7)
    for k in o1:
        assert np.array_equal(o1[k], o2[k]), k
    _, info1 = run(env, 7)
    s1 = env.get_state()["qpos"]
    _, info2 = run(env, 7)
    assert np.array_equal(s1, env.get_state()["qpos"]) and info1.extra["step"] == info2.extra["step"]
    layouts = []
    for seed in range(8):
        env.reset(seed)
        layouts.append(np.concatenate([env.object_pos(i)[:2] for i in range(2)]))
        assert np.linalg.norm(layouts[-1][:2] - layouts[-1][2:]) >= SMALL.min_separation - 1e-6
    assert len({tuple(np.round(x, 4)) for x in layouts}) == 8
    env.reset(8)
    assert not np.allclose(p1, [env.object_pos(i) for i in range(2)])


def test_state_holds_no_object_information(env: MujocoPickEnv) -> None:
    """Moving the cubes (and nothing else) changes the images but not one bit of the state."""
    env.reset(11)
    base = env.get_state()
    moved = {k: v.copy() for k, v in base.items()}
    for i, adr in enumerate(env._cube_qadr):
        moved["qpos"][adr : adr + 2] += (0.05, -0.08 + 0.16 * i)
    actions = [np.array([0.30, 0.05 * k, 0.20, 1.0], np.float32) for k in range(3)]
    runs = []
    for st in (base, moved):
        obs = [env.reset(11, init_state=st)]
        obs += [env.step(a)[0] for a in actions]  # the arm moves in free space, away from the cubes
        runs.append(obs)
    for a, b in zip(*runs, strict=True):
        assert np.array_equal(a["observation.state"], b["observation.state"])
    assert not np.array_equal(runs[0][0]["observation.images.front"], runs[1][0]["observation.images.front"])


def test_picking_the_other_cube_is_failure(env: MujocoPickEnv) -> None:
    for seed in (21, 22):
        task = env.task_for_seed(seed)
        _, info = run(env, seed, expert=PickExpert(target=1 - task))
        assert not info.success and info.extra["wrong_object"] and info.done
        assert info.extra["step"] < env.task.max_steps  # ends early, not by timeout
        _, info = run(env, seed)
        assert info.success and not info.extra["wrong_object"]


def test_a_blind_average_grasp_rarely_succeeds() -> None:
    """What a policy ignoring the cameras could do best: grasp at the workspace centre."""
    env = MujocoPickEnv(MujocoPickEnvConfig(image_size=32, render_size=64, max_steps=50))
    centre = np.array([np.mean(SMALL.object_x), np.mean(SMALL.object_y), env.cube_half])
    wins = 0
    for seed in range(20):
        env.reset(seed)
        ex = PickExpert()
        ex.reset(env)
        true_pos = env.object_pos
        for _ in range(env.task.max_steps):
            env.object_pos = lambda i: centre.copy()  # type: ignore[method-assign]
            act = ex.act(env)
            env.object_pos = true_pos  # type: ignore[method-assign]
            _, info = env.step(act)
            if info.done:
                break
        wins += info.success
    env.close()
    assert wins / 20 <= 0.2


def test_actions_are_checked_and_clipped(env: MujocoPickEnv) -> None:
    env.reset(0)
    with pytest.raises(ValueError, match="4 finite"):
        env.step(np.array([0.3, 0.0, np.nan, 1.0]))
    with pytest.raises(ValueError, match="4 finite"):
        env.step(np.zeros(3))
    before = env.eef_pos()
    env.step(np.array([2.0, 0.0, -1.0, -1.0]))  # far outside: pulled to max_target_step, above the table
    assert np.linalg.norm(env.eef_pos() - before) <= SMALL.max_target_step + 0.01
    assert env.eef_pos()[2] >= SMALL.target_low[2] - 0.01
    assert env.gripper_opening() < 0.01  # closed on nothing


def test_three_cube_variant() -> None:
    env = MujocoPickEnv(MujocoPickEnvConfig(image_size=32, render_size=64, n_objects=3))
    assert [t.instruction for t in env.tasks()][2] == "pick up the green cube"
    assert run(env, 5, task=2)[1].success
    env.close()
    with pytest.raises(ValueError, match="n_objects"):
        MujocoPickEnv(MujocoPickEnvConfig(n_objects=4))


def test_recording_noise_perturbs_the_path_not_the_labels() -> None:
    """DART: the expert's ``perturb`` moves the executed target while the recorded action stays the
    clean waypoint; the noisy expert still succeeds, and it lifts as soon as its fingers have closed."""
    from plug_vla.data.record import rollout_expert

    clean_env = MujocoPickEnv(MujocoPickEnvConfig(image_size=32, render_size=64, expert_noise=0.0))
    noisy_env = MujocoPickEnv(MujocoPickEnvConfig(image_size=32, render_size=64))  # the recorded default
    for seed in (5, 6, 7):
        clean, noisy = rollout_expert(clean_env, seed), rollout_expert(noisy_env, seed)
        assert clean.success and noisy.success
        noisy_env.reset(seed)
        cube = noisy_env.object_pos(noisy_env.target_index)[:2]
        off = ExpertStyle.sample(seed).grasp_offset[:2]
        acts = np.array([f["action"] for f in noisy.frames])
        states = np.array([f["observation.state"] for f in noisy.frames])
        before_close = acts[:, 3] > 0
        spread = acts[before_close, :2] - acts[before_close, :2][0]
        assert np.abs(spread).max() < 1e-6  # one clean waypoint xy until the fingers close
        assert np.allclose(acts[0, :2], cube + off, atol=1e-6)
        clean_path = np.array([f["observation.state"][:3] for f in clean.frames])
        n = min(len(clean_path), len(states))
        assert np.abs(clean_path[:n] - states[:n, :3]).max() > 0.005  # the executed path differs
        # lift rule: the first frame whose fingers read closed is labelled with a lift target
        closed = np.flatnonzero(states[:, 3] < 0.75 * noisy_env.finger_open_width)
        assert closed.size and acts[closed[0], 2] > acts[closed[0] - 1, 2] + 0.01
    clean_env.close()
    noisy_env.close()
