"""The ``plug_vla_safety`` lerobot processor step on its own: through lerobot's own pipeline class,
built from its registry name and config as ``PolicyProcessorPipeline.from_pretrained`` would."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

LOW, HIGH = [0.15, -0.35, 0.02], [0.62, 0.35, 0.35]
SPEC = {
    "command": "eef",
    "workspace_low": LOW,
    "workspace_high": HIGH,
    "gripper_dims": [3],
    "watchdog_s": None,
}


def _pipeline(tmp_path: Path):  # noqa: ANN202
    import lerobot_policy_plug_vla  # noqa: F401  (registers the step)
    from lerobot.processor import PolicyProcessorPipeline, ProcessorStepRegistry
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action

    cls = ProcessorStepRegistry.get("plug_vla_safety")
    step = cls(spec=SPEC, dim=4, log_path=str(tmp_path / "safety.jsonl"), policy_dir="p")
    pipe = PolicyProcessorPipeline(
        steps=[step], to_transition=policy_action_to_transition, to_output=transition_to_policy_action
    )
    pipe.save_pretrained(tmp_path / "saved", config_filename="post.json")
    again = PolicyProcessorPipeline.from_pretrained(
        tmp_path / "saved",
        config_filename="post.json",
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    assert again.steps[0].get_config() == step.get_config()  # round-trips through lerobot's files
    return pipe


def test_safety_step_holds_nan_and_clamps_into_the_box(tmp_path: Path) -> None:
    pipe = _pipeline(tmp_path)
    pipe.reset()
    ok = torch.tensor([[0.3, 0.0, 0.2, 1.0]])
    out0 = pipe(ok.clone())
    np.testing.assert_allclose(out0.numpy(), ok.numpy())
    out1 = pipe(torch.full((1, 4), float("nan")))
    np.testing.assert_allclose(out1.numpy(), ok.numpy())  # rejected: the last safe command held
    far = torch.tensor([[5.0, -3.0, 0.5, 0.2]])
    out2 = pipe(far.clone())
    want = np.concatenate([np.clip(far.numpy()[0, :3], LOW, HIGH), [0.2]])  # numpy's own clip
    np.testing.assert_allclose(out2.numpy()[0], want, atol=1e-6)
    pipe.reset()  # a new episode: no previous command to hold
    recs = [json.loads(x) for x in (tmp_path / "safety.jsonl").read_text().splitlines()]
    hits = [(r["episode"], r["step"], r["kind"]) for r in recs if r["event"] == "intervention"]
    assert hits == [(0, 1, "nonfinite"), (0, 2, "workspace")]
    assert [r["episode"] for r in recs if r["event"] == "episode_start"] == [0, 1]
    assert recs[0]["event"] == "session" and recs[0]["policy_dir"] == "p"
