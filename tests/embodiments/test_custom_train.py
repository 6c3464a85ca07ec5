"""A robot whose schema exists only in a YAML file trains 2 steps through the real CLI, and the policy
directory it writes serves that robot without the YAML file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from plug_vla.core.config import bind
from plug_vla.core.registry import EMBODIMENTS
from tests.conftest import run_cli

from .test_custom import SPEC


def test_yaml_robot_trains_two_steps_through_the_cli(tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from plug_vla.compose.policy import VLAPolicy
    from plug_vla.data.synthetic import write_synthetic_dataset

    spec = tmp_path / "yaml_arm.yaml"
    spec.write_text(SPEC)
    cls = EMBODIMENTS.get("custom")
    emb = cls(bind(cls.Config, {"spec": str(spec)}, where="embodiment"))
    root = write_synthetic_dataset(emb, tmp_path / "ds", episodes=3, frames=12)
    run = tmp_path / "run"
    r = run_cli(
        "train",
        "demo/pick",
        "embodiment=custom",
        f"++embodiment.spec='{spec}'",
        f"++data.datasets=[{{root: '{root}', repo_id: local/yaml_arm}}]",
        f"++run.dir='{run}'",
        "backbone.preset=tiny",
        "head.hidden=64",
        "head.n_layers=1",
        "data.batch_size=4",
        "trainer.max_steps=2",
        "trainer.enable_progress_bar=false",
    )
    assert r.returncode == 0, r.stderr[-4000:]
    assert json.loads(r.stdout[r.stdout.index("{") :])["steps"] == 2
    assert [json.loads(line)["step"] for line in (run / "steps.jsonl").read_text().splitlines()] == [1, 2]
    cfg = json.loads((run / "policy" / "config.json").read_text())
    assert cfg["embodiment"]["name"] == "custom" and cfg["embodiment"]["spec"]["name"] == "yaml_arm"

    spec.unlink()  # the policy directory carries the declaration inline
    policy = VLAPolicy.from_dir(run / "policy")
    item = LeRobotDataset("local/yaml_arm", root=root)[5]
    raw = {k: item[k].numpy() for k in ("observation.state",)}
    for c in policy.embodiment.cameras():
        raw[c.key] = (item[c.key] * 255).round().byte().permute(1, 2, 0).numpy()
    out = policy.predict_action(raw, item["task"])
    assert out.shape == (policy.head.horizon, policy.embodiment.raw_action_dim) == (8, 9)
    assert np.isfinite(out).all()
