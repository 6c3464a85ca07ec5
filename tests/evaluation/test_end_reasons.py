"""Invalid chunks through ``plug-vla eval``, and why every episode ended, in every path.

A NaN chunk (a policy with NaN weights, through the eval command) and an undecodable FAST sequence
(a real FAST head whose first generated token is end-of-sequence) are counted as invalid chunks; the
NaN one stops the episode before anything reaches the simulator, which would raise on it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from plug_vla.cli.main import main
from plug_vla.evaluation.evaluate import (
    Actor,
    ExpertActor,
    Job,
    format_table,
    run_episode,
    run_jobs,
    success_table,
)
from plug_vla.sims.mujoco.env import MujocoPickEnv, MujocoPickEnvConfig

REASONS = {"success", "wrong_object", "timeout", "env_done", "step_cap", "invalid_chunk", "safety_stop"}


def test_a_nan_chunk_through_eval_is_counted_and_ends_the_episode(
    tiny_policy_dir: Path, tmp_path: Path
) -> None:
    from safetensors.torch import load_file, save_file

    from plug_vla.core.io import sha256_file

    # a policy that predicts NaN (saving refuses non-finite weights, so the copy's file is edited and
    # its manifest entry renewed, as a bad conversion or a bit flip upstream of the manifest would)
    bad_dir = tmp_path / "nan_policy"
    shutil.copytree(tiny_policy_dir, bad_dir)
    weights = load_file(bad_dir / "model.safetensors")
    save_file(
        {k: v.fill_(float("nan")) if k.startswith("head.") else v for k, v in weights.items()},
        bad_dir / "model.safetensors",
    )
    manifest = json.loads((bad_dir / "manifest.json").read_text())
    manifest["files"]["model.safetensors"] = {
        "sha256": sha256_file(bad_dir / "model.safetensors"),
        "bytes": (bad_dir / "model.safetensors").stat().st_size,
    }
    (bad_dir / "manifest.json").write_text(json.dumps(manifest))
    out = tmp_path / "eval"
    args = ["eval", str(bad_dir), "sim=mujoco", "episodes=2", "video=0", f"out={out}", "sim.max_steps=5"]
    assert main(args) == 0
    recs = [json.loads(f.read_text()) for f in sorted((out / "episodes").glob("*.json"))]
    assert len(recs) == 2
    for rec in recs:  # the first chunk was NaN: counted, and nothing was sent (MuJoCo raises on NaN)
        assert (rec["ended"], rec["steps"], rec["chunks"], rec["invalid_chunks"]) == (
            "invalid_chunk",
            0,
            1,
            1,
        )
    summary = json.loads((out / "summary.json").read_text())
    row = summary["table"]["policy"]
    assert row["invalid_chunks"] == 2 and row["ended"] == {"invalid_chunk": 2}


def test_undecodable_fast_chunks_are_counted_and_the_fallback_runs(tmp_path: Path) -> None:
    from plug_vla.compose.build import build_policy
    from tests.serve.conftest import synthetic_stats

    torch.manual_seed(0)
    recipe = {
        "backbone": {"name": "timm", "preset": "tiny"},
        "head": {"name": "fast", "preset": "tiny", "horizon": 4},
        "embodiment": {"name": "demo_arm", "image_size": 32},
    }
    policy = build_policy(recipe, stats=synthetic_stats()).eval()
    head = policy.head
    head.fit(torch.randn(64, 4, 4).cumsum(1) * 0.1)  # a fitted vocabulary, as training would leave
    with torch.no_grad():
        head.decoder.out.bias[head.eos] = 1e4  # greedy decoding ends at once: an empty, undecodable sequence
    sim = {"name": "mujoco", "image_size": 32, "max_steps": 6}
    recs = run_jobs([Job(seed=5, task=0, actor="policy")], sim, policy=policy, show_progress=False)
    (rec,) = recs
    assert rec.chunks == rec.invalid_chunks == 2  # two predictions (horizon 4, 6 steps), both invalid
    assert rec.ended == "timeout" and rec.steps == 6  # the fallback (hold / zeros) is finite: it runs
    table = success_table(recs)
    assert table["policy"]["invalid_chunks"] == 2
    assert "invalid chunks (head fallback): 2 of 2" in format_table(table)


class NaNAfter(Actor):
    """The scripted expert until step ``n``, then a NaN command (a broken driver, a bad remote)."""

    name = "nan_after"

    def __init__(self, n: int) -> None:
        self.n, self.inner = n, ExpertActor()

    def reset(self, env: MujocoPickEnv) -> None:
        self.t = 0
        self.inner.reset(env)

    def act(self, env: MujocoPickEnv, obs: dict) -> np.ndarray:
        self.t += 1
        a = self.inner.act(env, obs)
        return a if self.t <= self.n else np.full_like(a, np.nan)


def test_a_non_finite_action_is_a_safety_stop_and_every_path_names_its_end() -> None:
    env = MujocoPickEnv(MujocoPickEnvConfig(image_size=32, render_size=64, max_steps=40))
    try:
        stop = run_episode(env, NaNAfter(3), seed=21, task=None)
        assert (stop.ended, stop.steps, stop.success) == ("safety_stop", 3, False)
        ok = run_episode(env, ExpertActor(), seed=21, task=None)
        cap = run_episode(env, ExpertActor(), seed=21, task=None, max_steps=2)
    finally:
        env.close()
    assert (ok.ended, cap.ended) == ("success", "step_cap")
    assert all(r.ended in REASONS for r in (stop, ok, cap))
    assert success_table([stop])["nan_after"]["ended"] == {"safety_stop": 1}


@pytest.mark.parametrize("reason", sorted(REASONS))
def test_every_end_reason_is_documented(reason: str) -> None:
    text = (Path(__file__).resolve().parents[2] / "docs" / "EVAL.md").read_text()
    assert f"`{reason}`" in text
