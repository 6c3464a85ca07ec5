"""lerobot's own ACT, trained 20 steps by ``lerobot-train`` on our demo recording, in ``plug-vla eval``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import run_cli

BIN = Path(sys.executable).parent


@pytest.fixture(scope="session")
def act_dir(tmp_path_factory: pytest.TempPathFactory, tiny_demo_dataset: Path) -> Path:
    out = tmp_path_factory.mktemp("act") / "run"
    cmd = [
        str(BIN / "lerobot-train"),
        "--policy.type=act",
        "--dataset.repo_id=local/demo_pick",
        f"--dataset.root={tiny_demo_dataset}",
        "--steps=20",
        "--batch_size=2",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.pretrained_backbone_weights=null",  # no download: the ResNet trains from scratch
        "--policy.chunk_size=8",
        "--policy.n_action_steps=8",
        "--policy.dim_model=64",
        "--policy.dim_feedforward=128",
        "--policy.n_encoder_layers=1",
        "--policy.n_decoder_layers=1",
        "--policy.use_vae=false",
        f"--output_dir={out}",
        "--wandb.enable=false",
        "--save_freq=20",
        "--num_workers=0",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
    assert r.returncode == 0, r.stderr[-4000:]
    return out / "checkpoints" / "last" / "pretrained_model"


def test_lerobot_act_in_plug_vla_eval(act_dir: Path, tmp_path: Path) -> None:
    r = run_cli(
        "eval",
        str(act_dir),
        "sim=mujoco",
        "episodes=2",
        "video=0",
        "max_steps=6",
        f"out={tmp_path}",
        "actors=policy,blank",
    )
    assert r.returncode == 0, r.stderr[-4000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["table"]["policy"]["n"] == 2 and summary["table"]["blank"]["n"] == 2
    eps = sorted((tmp_path / "episodes").glob("policy_*.json"))
    recs = [json.loads(p.read_text()) for p in eps]
    assert sorted(r["seed"] for r in recs) == [1_000_000, 1_000_001]  # the harness's own seeds
    assert all(r["steps"] == 6 or r["ended"] != "step_cap" for r in recs)


def test_lerobot_policy_matches_lerobot_itself(act_dir: Path) -> None:
    """The harness's adapter returns what lerobot's own select_action returns on the same frame."""
    import torch
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies import get_policy_class, make_pre_post_processors
    from lerobot.policies.utils import prepare_observation_for_inference

    from plug_vla.evaluation.lerobot_policy import load_eval_policy
    from plug_vla.sims.mujoco.env import MujocoPickEnv

    env = MujocoPickEnv()
    obs = env.reset(seed=3, task=0)
    mine = load_eval_policy(act_dir)
    mine.reset()
    a = mine.predict_action(obs, env.instruction)
    cfg = PreTrainedConfig.from_pretrained(act_dir)
    cfg.device = "cpu"
    pol = get_policy_class("act").from_pretrained(act_dir, config=cfg).eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(act_dir))
    frame = {k: np.asarray(obs[k]) for k in cfg.input_features}
    with torch.inference_mode():
        ref = post(pol.select_action(pre(prepare_observation_for_inference(frame, torch.device("cpu"), "x"))))
    np.testing.assert_allclose(a[0], ref.numpy().reshape(-1), atol=1e-5)
    env.close()
