"""``plug-vla eval --server URL``: the server alone stands in for the policy directory.

The simulator's process loads no policy (the loaders are made to fail): cameras, state and action keys,
the chunk size, the command mapping and the recipe's ``sim`` / ``eval`` sections come from the metadata
frame, and the executed actions equal those of ``plug-vla eval <policy_dir>`` in process.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tests.serve.conftest import TINY_RECIPE, synthetic_stats

STEPS = 8


@pytest.fixture(scope="module")
def recipe_policy_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The serve tests' tiny policy, its recipe naming the simulator and how to execute chunks."""
    from plug_vla.compose.build import build_policy

    torch.manual_seed(1)
    recipe = {
        **TINY_RECIPE,
        "sim": {"name": "mujoco", "image_size": 32, "max_steps": STEPS},
        "eval": {"replan_every": 3, "episodes": 1},
    }
    policy = build_policy(recipe, stats=synthetic_stats())
    return policy.save_policy_dir(tmp_path_factory.mktemp("client") / "step0000007")


def _executed(monkeypatch: pytest.MonkeyPatch, argv: list[str], capsys: Any) -> tuple[np.ndarray, str]:
    from plug_vla.cli.main import main
    from plug_vla.sims.mujoco.env import MujocoPickEnv

    executed: list[np.ndarray] = []
    real_step = MujocoPickEnv.step

    def step(self: MujocoPickEnv, action: np.ndarray) -> Any:
        executed.append(np.asarray(action, dtype=np.float32).copy())
        return real_step(self, action)

    with monkeypatch.context() as m:
        m.setattr(MujocoPickEnv, "step", step)
        rc = main(argv)
    out = capsys.readouterr().out
    assert rc == 0, out
    return np.stack(executed), out


def test_eval_with_only_the_server_url_matches_in_process(
    recipe_policy_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: Any
) -> None:
    from plug_vla.compose.policy import VLAPolicy
    from plug_vla.serve.server import PolicyServer, ServerConfig

    torch.set_num_threads(1)
    local, _ = _executed(
        monkeypatch, ["eval", str(recipe_policy_dir), "video=false", f"out={tmp_path / 'a'}"], capsys
    )
    assert local.shape == (STEPS, 4)  # the recipe's sim (max_steps) and eval.episodes=1

    served = VLAPolicy.from_dir(recipe_policy_dir)
    cfg = ServerConfig(port=0, torch_threads=1, ckpt_path=str(recipe_policy_dir))
    server = PolicyServer(served, cfg).start_in_thread()
    calls: list[int] = []
    real_predict = served.predict_action

    def counted(*a: Any, **kw: Any) -> Any:
        calls.append(1)
        return real_predict(*a, **kw)

    def no_weights(*a: Any, **kw: Any) -> Any:
        raise AssertionError("eval --server loaded a policy in the simulator's process")

    try:
        monkeypatch.setattr(served, "predict_action", counted)
        monkeypatch.setattr(VLAPolicy, "from_dir", classmethod(no_weights))
        monkeypatch.setattr("plug_vla.evaluation.lerobot_policy.load_eval_policy", no_weights)
        remote, out = _executed(
            monkeypatch, ["eval", "--server", server.url, "video=false", f"out={tmp_path / 'b'}"], capsys
        )
    finally:
        server.stop()
    np.testing.assert_allclose(remote, local, atol=1e-5, rtol=0)
    assert len(calls) == -(-STEPS // 3)  # the recipe's eval.replan_every=3, read from the metadata
    assert "replanning every 3 of the 4 actions of a chunk (the recipe's eval.replan_every)" in out, out
    (rec,) = [json.loads(p.read_text()) for p in (tmp_path / "b" / "episodes").glob("*.json")]
    assert rec["steps"] == STEPS and rec["actor"] == "policy"


def test_eval_refuses_a_server_without_our_metadata(monkeypatch: pytest.MonkeyPatch) -> None:
    """An openpi server (no plug_vla description) cannot stand in for the policy directory: one clear error."""
    from plug_vla.cli.main import main
    from plug_vla.serve import client

    class Bare:
        def __init__(self, url: str, **kw: Any) -> None:
            self.url, self.metadata = url, {"server": "openpi"}

        require_description = client.RemotePolicy.require_description

    monkeypatch.setattr(client, "RemotePolicy", Bare)
    assert main(["eval", "--server", "ws://127.0.0.1:9", "sim=mujoco"]) == 2
