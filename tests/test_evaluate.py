"""The episode runner's records say why each episode stopped, and the table counts it."""

from __future__ import annotations

import numpy as np
import pytest

from plug_vla.evaluation.evaluate import (
    Actor,
    ExpertActor,
    ZeroActor,
    format_table,
    run_episode,
    success_table,
)
from plug_vla.sims.mujoco.env import MujocoPickEnv, MujocoPickEnvConfig
from plug_vla.sims.mujoco.expert import PickExpert


class WrongCube(Actor):
    """The scripted expert aimed at the cube the instruction does not name."""

    name = "wrong"

    def reset(self, env: MujocoPickEnv) -> None:
        self.expert = PickExpert(target=1 - env.target_index, waypoints=True)
        self.expert.reset(env)

    def act(self, env: MujocoPickEnv, obs: dict) -> np.ndarray:
        return np.asarray(self.expert.act(env), dtype=np.float32)


@pytest.fixture(scope="module")
def env() -> MujocoPickEnv:
    e = MujocoPickEnv(MujocoPickEnvConfig(image_size=32, render_size=64, max_steps=40))
    yield e
    e.close()


def test_each_way_an_episode_ends_is_recorded(env: MujocoPickEnv) -> None:
    recs = [
        run_episode(env, ExpertActor(), seed=21, task=None),
        run_episode(env, WrongCube(), seed=21, task=None),
        run_episode(env, ZeroActor(4), seed=21, task=None),  # holds still until the sim's cap
        run_episode(env, ZeroActor(4), seed=21, task=None, max_steps=5),  # the runner's cap first
    ]
    assert [r.ended for r in recs] == ["success", "wrong_object", "timeout", "step_cap"]
    assert [r.success for r in recs] == [True, False, False, False]
    assert recs[2].steps == 40 and recs[3].steps == 5

    table = success_table(recs)
    assert table["zero"]["ended"] == {"step_cap": 1, "timeout": 1}
    assert table["wrong"]["ended"] == {"wrong_object": 1}
    assert "ended: step_cap 1, timeout 1" in format_table(table)
