"""plug_vla policies in lerobot's own deployment tool, on a plug_vla simulator behind lerobot's Robot.

One ``lerobot-rollout --strategy.type=episodic`` session (2 short episodes, the tiny 2-step policy)
is shared: a NaN and an out-of-workspace action are forced into each episode
(``PLUG_VLA_FAULT_ACTION``) and must be stopped by the ``plug_vla_safety`` postprocessor step,
counted in its log, and absent from the recorded dataset; ``plug-vla report`` then reads that
session. The held / clamped values are checked against numpy (np.clip, the previous recorded
action), not against the filter.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import run_cli

BIN = Path(sys.executable).parent
# the demo sim's EEF target box (MujocoPickEnvConfig.target_low / target_high): the workspace the
# safety filter enforces on eef commands [x, y, z, gripper]
LOW, HIGH = [0.15, -0.35, 0.02], [0.62, 0.35, 0.35]
MAX_STEPS = 8
FAULTS = "nan@1,far@2"


def rollout_cmd(
    policy: Path, root: Path, logs: Path, episodes: int, episode_s: float, *extra: str
) -> list[str]:
    return [
        str(BIN / "lerobot-rollout"),
        "--strategy.type=episodic",
        "--policy.type=plug_vla",
        f"--policy.policy_dir={policy}",
        f"--policy.safety_log={logs / 'safety.jsonl'}",
        "--robot.type=plug_vla_sim",
        f"--robot.log_dir={logs}",
        f"--robot.max_steps={MAX_STEPS}",
        "--robot.seed=500",
        "--dataset.repo_id=local/rollout_interop",
        f"--dataset.root={root}",
        "--dataset.single_task=pick up the red cube",
        f"--dataset.num_episodes={episodes}",
        f"--dataset.episode_time_s={episode_s}",
        "--dataset.reset_time_s=0",
        "--dataset.fps=10",
        "--fps=10",
        "--dataset.push_to_hub=false",
        "--play_sounds=false",
        "--return_to_initial_position=false",
        *extra,
    ]


def _env(**kw: str) -> dict[str, str]:
    e = dict(os.environ)
    e.update({"MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", **kw})
    return e


@pytest.fixture(scope="session")
def safety_yaml(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("safety") / "safety.yaml"
    p.write_text(
        "command: eef\neef_dims: [0, 1, 2]\n"
        f"workspace_low: {LOW}\nworkspace_high: {HIGH}\n"
        "gripper_dims: [3]\ngripper_range: [-1.0, 1.0]\nwatchdog_s: null\n"
    )
    return p


@pytest.fixture(scope="session")
def rollout(tmp_path_factory: pytest.TempPathFactory, tiny_policy_dir: Path, safety_yaml: Path) -> Path:
    root = tmp_path_factory.mktemp("rollout") / "ds"
    logs = root / "plug_vla"
    cmd = rollout_cmd(tiny_policy_dir, root, logs, 2, 12.0, f"--policy.safety={safety_yaml}")
    r = subprocess.run(
        cmd, capture_output=True, text=True, env=_env(PLUG_VLA_FAULT_ACTION=FAULTS), timeout=900
    )
    assert r.returncode == 0, r.stderr[-4000:]
    return root


def _frames(root: Path) -> tuple[np.ndarray, np.ndarray]:
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/rollout_interop", root=root)
    assert ds.num_episodes == 2
    hf = ds.hf_dataset.with_format("numpy")
    return np.stack(hf["action"]), np.asarray(hf["episode_index"])


def test_rollout_records_a_dataset_with_filtered_actions(rollout: Path) -> None:
    actions, episode = _frames(rollout)
    assert np.isfinite(actions).all()  # the NaN never reached the robot nor the dataset
    xyz = actions[:, :3]
    assert (xyz >= np.array(LOW) - 1e-6).all() and (xyz <= np.array(HIGH) + 1e-6).all()
    safety = [json.loads(x) for x in (rollout / "plug_vla" / "safety.jsonl").read_text().splitlines()]
    hits = [r for r in safety if r["event"] == "intervention"]
    for ep in (0, 1):
        a = actions[episode == ep]
        kinds = {(r["step"], r["kind"]) for r in hits if r["episode"] == ep}
        assert len(a) >= 3, f"episode {ep}: {len(a)} frames in 12 s (machine too loaded?)"
        assert (1, "nonfinite") in kinds and (2, "workspace") in kinds, kinds
        np.testing.assert_allclose(a[1], a[0], atol=1e-6)  # NaN rejected: the last safe command held
        far = next(r for r in hits if r["episode"] == ep and r["step"] == 2 and r["kind"] == "workspace")
        want = np.clip(np.array(far["raw"][:3]), LOW, HIGH)
        np.testing.assert_allclose(a[2, :3], want, atol=1e-5)  # clamped into the box, as recorded
    outcomes = [json.loads(x) for x in (rollout / "plug_vla" / "episodes.jsonl").read_text().splitlines()]
    assert [o["seed"] for o in outcomes] == [500, 501]  # one scene per lerobot episode, in order
    assert all(0 < o["steps"] <= MAX_STEPS for o in outcomes)


def test_report_on_the_rollout(rollout: Path, tmp_path: Path) -> None:
    r = run_cli("report", str(rollout), "--out", str(tmp_path / "rep"))
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    (ck,) = rep["checkpoints"].values()
    assert ck["episodes"] == 2 and ck["judged"] == 2
    safety = [json.loads(x) for x in (rollout / "plug_vla" / "safety.jsonl").read_text().splitlines()]
    kinds: dict[str, int] = {}
    for rec in safety:
        if rec["event"] == "intervention":
            kinds[rec["kind"]] = kinds.get(rec["kind"], 0) + 1
    assert ck["violations"] == kinds and kinds["nonfinite"] == 2 and kinds["workspace"] >= 2
    outcomes = [json.loads(x) for x in (rollout / "plug_vla" / "episodes.jsonl").read_text().splitlines()]
    steps = sum(o["steps"] for o in outcomes)
    assert ck["actions"] == steps
    assert ck["intervention_rate"] == pytest.approx(ck["interventions"] / steps)
    assert ck["success_rate"] == pytest.approx(np.mean([o["success"] for o in outcomes]))
    assert (tmp_path / "rep" / "report.md").read_text().count("|") > 10
    assert (tmp_path / "rep" / "report.png").stat().st_size > 1000


def test_sigint_mid_episode_leaves_a_valid_dataset(tmp_path: Path, tiny_policy_dir: Path) -> None:
    """SIGINT (lerobot's emergency stop path): the episode ends where it is, the dataset is finalized."""
    root, logs = tmp_path / "ds", tmp_path / "ds" / "plug_vla"
    cmd = rollout_cmd(tiny_policy_dir, root, logs, 3, 60.0, "--robot.max_steps=1000")
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env())
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and not (logs / "safety.jsonl").exists() and p.poll() is None:
        time.sleep(0.5)  # the policy, robot and dataset are up once the safety step has started
    # lerobot writes each recorded frame's images to disk before encoding: a few frames into episode 0
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(root.rglob("*.png"))) < 6 and p.poll() is None:
        time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 0, out[-4000:]
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/rollout_interop", root=root)
    assert ds.num_episodes == 1 and 0 < ds.num_frames < 600  # cut short, saved, readable
    assert np.isfinite(np.stack(ds.hf_dataset.with_format("numpy")["action"])).all()
    (o,) = [json.loads(x) for x in (logs / "episodes.jsonl").read_text().splitlines()]
    assert o["ended"] == "cut" and o["steps"] == ds.num_frames  # every recorded command was executed


def test_real_driver_without_hardware_fails_at_once(tmp_path: Path, tiny_policy_dir: Path) -> None:
    root = tmp_path / "ds"
    cmd = rollout_cmd(tiny_policy_dir, root, tmp_path / "logs", 1, 5.0)
    cmd = [c for c in cmd if not c.startswith("--robot.")] + [
        "--robot.type=so100_follower",
        "--robot.port=/dev/ttyPLUGVLA_NONE",
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=600)
    assert r.returncode != 0
    assert "/dev/ttyPLUGVLA_NONE" in r.stderr  # lerobot's own error names the port
    assert not root.exists()  # nothing half-started: no dataset, no log
    assert not (tmp_path / "logs").exists()
