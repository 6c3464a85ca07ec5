"""The trained demo policy served by ``plug-vla serve`` and run in process: the same action at every
step (within 1e-6), the same outcome in every episode, the task solved on half the seeds or more,
and far less often when the policy is told the scene's other cube. ``plug-vla eval --server`` runs
the same full MuJoCo episodes through the server and agrees. Episodes replan as the demo recipe
evaluates (``eval.replan_every``, 4 of the 8 actions).

Why these bars: CPU training is not bit-reproducible, so each draw of the demo policy differs
(docs/EVAL.md, "Run-to-run spread"); the suite evaluates the draw committed in
tests/fixtures/demo_policy/ (its make_fixture.sh trains it, ~20 minutes), and PLUG_VLA_TRAIN_DEMO=1
trains a fresh one in the session instead. Without the stem FiLM most draws never learnt to read the
instruction (38-50% held-out, the same with the other instruction); on these 12 seeds such a policy
solves 7/12 both ways, so it passes a success bar alone but fails the gap (4 episodes). With it,
the measured draws solve 100% held-out and 0% told the other cube.

Uses tests/conftest.py's session ``demo_policy_dir``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import run_cli
from tests.serve.conftest import ServeProcess, start_serve

EPISODES = 12
SEED0 = 1_000_000  # plug-vla eval's default first seed: the CLI run below plays the same episodes
MIN_SUCCESS = 0.5
MIN_GAP = 4  # episodes won with the true instruction minus with the other one


@pytest.fixture(scope="module")
def trained_server(demo_policy_dir: Path) -> Iterator[ServeProcess]:
    with start_serve(demo_policy_dir) as sp:
        yield sp


@pytest.fixture(scope="module")
def trained_policy(demo_policy_dir: Path) -> Any:
    import torch

    from plug_vla.compose.policy import VLAPolicy

    torch.set_num_threads(1)  # as the server (--torch-threads 1): the same kernels, the same sums
    return VLAPolicy.from_dir(demo_policy_dir)


def _replan(policy: Any) -> int:
    """The recipe's evaluation replanning interval (the demo recipe: 4)."""
    k = (policy.meta.recipe.get("eval") or {}).get("replan_every")
    assert k, "the demo recipe names eval.replan_every"
    return int(k)


def _sim_node(policy: Any) -> dict[str, Any]:
    """The sim ``plug-vla eval <dir>`` builds: the recipe's sim node."""
    node = dict(policy.meta.recipe.get("sim") or {})
    assert node.get("name") == "mujoco", node
    return node


def _play(policy: Any, sim_node: dict[str, Any], replan: int) -> list[tuple[Any, np.ndarray]]:
    """EPISODES episodes as ``plug-vla eval`` schedules them (seed0 + i, tasks in turn), actions recorded."""
    from plug_vla.evaluation.evaluate import PolicyActor, make_sim, run_episode

    class Recording(PolicyActor):
        def act(self, env: Any, obs: dict[str, Any]) -> np.ndarray:
            a = super().act(env, obs)
            self.steps.append(a.copy())
            return a

    env = make_sim(sim_node)
    tasks = [t.index for t in env.tasks()]
    out = []
    try:
        for i in range(EPISODES):
            actor = Recording(policy, replan)
            actor.steps = []
            rec = run_episode(env, actor, seed=SEED0 + i, task=tasks[i % len(tasks)])
            out.append((rec, np.stack(actor.steps)))
    finally:
        env.close()
    return out


@pytest.fixture(scope="module")
def in_process(trained_policy: Any) -> list[tuple[Any, np.ndarray]]:
    return _play(trained_policy, _sim_node(trained_policy), _replan(trained_policy))


def test_trained_policy_same_actions_and_outcomes_through_the_server(
    trained_server: ServeProcess, trained_policy: Any, in_process: list[tuple[Any, np.ndarray]]
) -> None:
    from plug_vla.serve.client import RemotePolicy

    with RemotePolicy(
        trained_server.url, embodiment=trained_policy.embodiment, horizon=trained_policy.head.horizon
    ) as remote:
        served = _play(remote, _sim_node(trained_policy), _replan(trained_policy))
    for (rec_l, act_l), (rec_r, act_r) in zip(in_process, served, strict=True):
        assert (rec_r.seed, rec_r.task) == (rec_l.seed, rec_l.task)
        assert act_r.shape == act_l.shape and len(act_l) == rec_l.steps == rec_r.steps, (rec_l, rec_r)
        np.testing.assert_allclose(act_r, act_l, atol=1e-6, rtol=0, err_msg=f"seed {rec_l.seed}")
        assert rec_r.success == rec_l.success and rec_r.subtasks == rec_l.subtasks


def test_trained_policy_reaches_the_success_bar_and_reads_the_instruction(
    trained_policy: Any, in_process: list[tuple[Any, np.ndarray]]
) -> None:
    """Success on half the seeds, and far less when told the scene's other cube: a policy blind to
    the instruction picks either cube, so it scores about the same both ways (38-50% each)."""
    from plug_vla.evaluation.evaluate import build_actor, make_sim, run_episode

    wins = sum(rec.success for rec, _ in in_process)
    env = make_sim(_sim_node(trained_policy))
    try:
        actor = build_actor(
            "other_instruction", trained_policy, env, _replan(trained_policy)
        )  # eval's control
        told_other = sum(
            run_episode(env, actor, seed=rec.seed, task=rec.task).success for rec, _ in in_process
        )
    finally:
        env.close()
    assert wins >= MIN_SUCCESS * EPISODES, f"trained demo policy: {wins}/{EPISODES} episodes"
    assert wins - told_other >= MIN_GAP, (
        f"the policy does not read the instruction: {wins}/{EPISODES} told the named cube, "
        f"{told_other}/{EPISODES} told the other one"
    )


def _served(server: ServeProcess) -> int:
    """Requests the server has logged as answered."""
    return sum("req" in line and " ok:" in line for line in server.lines)


def test_plug_vla_eval_full_episodes_through_the_server(
    trained_server: ServeProcess,
    demo_policy_dir: Path,
    trained_policy: Any,
    in_process: list[tuple[Any, np.ndarray]],
    tmp_path: Path,
) -> None:
    """The CLI path (simulator in the eval process, policy in the server): full episodes, same outcomes."""
    from plug_vla.evaluation.evaluate import make_sim

    env = make_sim(_sim_node(trained_policy))
    cap = env.tasks()[0].max_steps
    env.close()
    replan = _replan(trained_policy)
    before = _served(trained_server)
    r = run_cli(
        "eval",
        str(demo_policy_dir),
        "sim=mujoco",
        f"episodes={EPISODES}",
        f"seed={SEED0}",
        "video=0",
        f"out={tmp_path}",
        "--server",
        trained_server.url,
        timeout=900,
    )  # fmt: skip  (no replan_every=: eval defaults to the interval the recipe saved with the policy)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert f"replanning every {replan} of the" in r.stdout and "eval.replan_every" in r.stdout
    assert "pick up the red cube" in r.stdout and "pick up the blue cube" in r.stdout
    recs = sorted(
        (json.loads(p.read_text()) for p in (tmp_path / "episodes").glob("*.json")), key=lambda d: d["seed"]
    )
    assert [(d["seed"], d["task"]) for d in recs] == [(rec.seed, rec.task) for rec, _ in in_process]
    for d, (rec, _) in zip(recs, in_process, strict=True):
        assert (d["success"], d["steps"], d["ended"]) == (rec.success, rec.steps, rec.ended), (d, rec)
        assert (d["ended"] == "success") == d["success"]
        assert d["steps"] <= cap  # full episodes: ended by the env (success, wrong cube, step cap)
    chunks = sum(-(-rec.steps // replan) for rec, _ in in_process)  # a chunk per `replan` steps
    deadline = time.monotonic() + 10  # the server's log lines arrive through a pipe
    while _served(trained_server) - before < chunks and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _served(trained_server) - before >= chunks
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["table"]["policy"]["success"] == pytest.approx(
        np.mean([rec.success for rec, _ in in_process])
    )
