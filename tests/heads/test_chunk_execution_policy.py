"""ChunkExecution through a real policy: the evaluation actor and `plug-vla eval chunking.*=`.

The tiny demo policy (2 training steps) predicts distinct chunks at every step of a MuJoCo episode,
which is all the ensembling formula needs; RTC's hand-over is checked in the head's model space.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from plug_vla.compose.policy import VLAPolicy
from plug_vla.evaluation.evaluate import PolicyActor
from plug_vla.heads.chunking import ChunkExecution
from plug_vla.sims.mujoco.env import MujocoPickEnv
from tests.conftest import run_cli


@pytest.fixture(scope="module")
def policy(tiny_policy_dir: Path) -> VLAPolicy:
    torch.set_num_threads(1)
    return VLAPolicy.from_dir(tiny_policy_dir).eval()


@pytest.fixture(scope="module")
def env():  # type: ignore[no-untyped-def]
    e = MujocoPickEnv(MujocoPickEnv.Config())
    yield e
    e.close()


def record_predictions(actor: PolicyActor) -> list[torch.Tensor]:
    """Wrap the executor's predictor: every raw chunk the policy produced, in order."""
    chunks: list[torch.Tensor] = []
    inner = actor.executor.predict

    def predict(obs, prefix, weights):  # type: ignore[no-untyped-def]
        out = inner(obs, prefix, weights)
        chunks.append(out.clone())
        return out

    actor.executor.predict = predict
    return chunks


def test_ensembling_actor_runs_the_act_weighted_mean_of_the_policy_chunks(policy: VLAPolicy, env) -> None:  # type: ignore[no-untyped-def]
    decay, h = 0.5, policy.head.horizon
    actor = PolicyActor(policy, ChunkExecution(mode="ensemble", ensemble_decay=decay))
    obs = env.reset(seed=3, task=0)
    actor.reset(env)
    chunks = record_predictions(actor)
    executed = []
    for _ in range(h + 2):
        a = actor.act(env, obs)
        executed.append(a)
        obs, _ = env.step(a)
    assert len(chunks) == h + 2 and actor.chunks == h + 2  # one prediction per step
    assert float((chunks[0][0, 1] - chunks[1][0, 0]).abs().max()) > 1e-4  # chunks really differ
    for t, got in enumerate(executed):
        cover = [s for s in range(t + 1) if t - s < h]  # oldest first
        w = [math.exp(-decay * i) for i in range(len(cover))]
        want = sum(wi * chunks[s][0, t - s].double() for wi, s in zip(w, cover, strict=True)) / sum(w)
        np.testing.assert_allclose(got, want.numpy(), rtol=1e-5, atol=1e-6)


def test_rtc_actor_hands_the_old_tail_to_the_head_in_model_space(policy: VLAPolicy, env) -> None:  # type: ignore[no-untyped-def]
    h, k = policy.head.horizon, 2
    actor = PolicyActor(policy, ChunkExecution(mode="rtc", execute=k))
    seen: list[dict] = []
    model_chunks: list[torch.Tensor] = []
    inner = policy.predict_chunk

    def predict_chunk(obs, **kw):  # type: ignore[no-untyped-def]
        seen.append(kw)
        out = inner(obs, **kw)
        model_chunks.append(out.actions.clone())
        return out

    policy.predict_chunk = predict_chunk  # type: ignore[method-assign]
    try:
        obs = env.reset(seed=4, task=1)
        actor.reset(env)
        for _ in range(k + 1):
            obs, _ = env.step(actor.act(env, obs))
    finally:
        del policy.predict_chunk
    assert len(seen) == 2 and seen[0] == {}
    prefix, weights = seen[1]["prefix_actions"], seen[1]["prefix_weights"]
    # the old chunk's unexecuted actions, decoded and taken back to model space: the chunk itself
    torch.testing.assert_close(prefix[:, : h - k], model_chunks[0][:, k:], rtol=1e-4, atol=1e-4)
    assert prefix.shape == model_chunks[0].shape and float(weights[: h - k].min()) > 0
    assert float(weights[h - k :].abs().max()) == 0.0


def test_eval_command_reads_the_chunking_option(tiny_policy_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    r = run_cli(
        "eval",
        str(tiny_policy_dir),
        "sim=mujoco",
        "episodes=1",
        "video=0",
        f"out={out}",
        "chunking.mode=ensemble",
        "chunking.ensemble_decay=0.2",
        "sim.max_steps=6",
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "temporal ensembling: a chunk every 1 of" in r.stdout and "exp(-0.2 i)" in r.stdout
    recs = [json.loads(f.read_text()) for f in sorted((out / "episodes").glob("*.json"))]
    assert recs and all(rec["chunks"] == rec["steps"] for rec in recs)  # a prediction every step
    assert all(rec["invalid_chunks"] == 0 and rec["ended"] for rec in recs)
