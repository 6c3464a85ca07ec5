"""Policy directories: round trip, integrity (truncation, flipped bytes), refusal on mismatch."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from plug_vla.compose.policy import VLAPolicy
from plug_vla.core.io import IntegrityError, verify_manifest
from plug_vla.embodiments.transforms import StatsError
from plug_vla.sims.mujoco.env import MujocoPickEnv


@pytest.fixture
def policy_copy(tiny_policy_dir: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "policy"
    shutil.copytree(tiny_policy_dir, dst)
    return dst


def test_round_trip_same_actions(tiny_policy_dir: Path, tmp_path: Path) -> None:
    p = VLAPolicy.from_dir(tiny_policy_dir)
    env = MujocoPickEnv()
    obs = env.reset(seed=5)
    a = p.predict_action(obs, env.instruction)
    p.save_policy_dir(tmp_path / "again")
    b = VLAPolicy.from_dir(tmp_path / "again").predict_action(obs, env.instruction)
    assert a.shape == (p.head.horizon, 4)
    np.testing.assert_array_equal(a, b)
    verify_manifest(tmp_path / "again")


def test_truncated_weights_named(policy_copy: Path) -> None:
    w = policy_copy / "model.safetensors"
    w.write_bytes(w.read_bytes()[:-100])
    with pytest.raises(IntegrityError, match="model.safetensors.*truncated"):
        VLAPolicy.from_dir(policy_copy)


def test_flipped_byte_named(policy_copy: Path) -> None:
    w = policy_copy / "model.safetensors"
    data = bytearray(w.read_bytes())
    data[len(data) // 2] ^= 0x10
    w.write_bytes(bytes(data))
    with pytest.raises(IntegrityError, match="model.safetensors.*sha256"):
        VLAPolicy.from_dir(policy_copy)


def test_schema_mismatch_refused(policy_copy: Path) -> None:
    cfg = json.loads((policy_copy / "config.json").read_text())
    cfg["embodiment"]["image_size"] = 64  # the policy was trained on 96 px cameras
    (policy_copy / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(IntegrityError, match="schema.json does not match"):
        VLAPolicy.from_dir(policy_copy, verify=False)


def test_stats_mismatch_refused(policy_copy: Path) -> None:
    stats = json.loads((policy_copy / "stats.json").read_text())
    key = next(k for k in stats if k.startswith("state:"))
    stats[key]["std"] = [0.0] * len(stats[key]["std"])
    (policy_copy / "stats.json").write_text(json.dumps(stats))
    with pytest.raises(StatsError, match="zero variance"):
        VLAPolicy.from_dir(policy_copy, verify=False)


def test_eval_refuses_other_embodiment_sim(tiny_policy_dir: Path) -> None:
    from tests.conftest import run_cli

    r = run_cli("eval", str(tiny_policy_dir), "sim=maniskill", "episodes=1")
    assert r.returncode == 2
    assert "trained for 'demo_arm'" in r.stderr or "unknown sim" in r.stderr


def test_predict_action_predicts_in_eval_mode_and_leaves_the_mode_as_it_was(
    tiny_policy_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A training-mode policy predicts as in eval mode and goes back to training; an eval-mode one is
    not switched again (``eval()`` walks every submodule: ~2 ms per call at 8B, bench/NOTES.md)."""
    p = VLAPolicy.from_dir(tiny_policy_dir)
    env = MujocoPickEnv()
    obs = env.reset(seed=6)
    assert not p.training
    ref = p.predict_action(obs, env.instruction)
    p.train()
    np.testing.assert_array_equal(p.predict_action(obs, env.instruction), ref)
    assert p.training and p.head.training
    p.eval()
    switches: list[bool] = []
    monkeypatch.setattr(p, "train", lambda mode=True: switches.append(mode))
    np.testing.assert_array_equal(p.predict_action(obs, env.instruction), ref)
    assert switches == []
