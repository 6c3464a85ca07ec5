"""``plug-vla eval <policy> sim=libero`` under StarVLA's LIBERO client protocol, carried by the policy dir.

The policy is a real tiny one (timm tiny + oft tiny on a state-free ``libero_franka`` with 224 px cameras
and StarVLA's 1 open / 0 close gripper data) whose directory's recipe says ``sim: {name: libero, protocol:
starvla}``, as an imported StarVLA run's does. Two short LIBERO-Goal episodes run through the CLI's own
entry point; spies on the real methods record what the policy received and what LIBERO executed, and
the expectation is computed independently from LIBERO's raw renders with PIL (StarVLA's client: rotate
180 degrees, then ``Image.resize((224, 224), Image.BILINEAR)``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tests.serve.conftest import synthetic_stats

pytest.importorskip("libero", reason="libero not installed (.[sims])")

H = 4


@pytest.fixture(scope="module")
def protocol_policy_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from plug_vla.compose.build import build_policy

    torch.manual_seed(0)
    stats = synthetic_stats(8, 7)
    del stats["observation.state"]
    recipe = {
        "backbone": {"name": "timm", "preset": "tiny"},
        "head": {"name": "oft", "preset": "tiny", "horizon": H},
        "embodiment": {
            "name": "libero_franka",
            "state_key": None,
            "gripper_convention": "open_1_close_0",
            "image_shapes": {"image": [3, 224, 224], "wrist_image": [3, 224, 224]},
        },
        "sim": {"name": "libero", "protocol": "starvla"},
        "eval": {"replan_every": 1},  # the protocol overrides it: StarVLA runs whole chunks
    }
    policy = build_policy(recipe, stats=stats)
    return policy.save_policy_dir(tmp_path_factory.mktemp("protocol") / "policy")


def run_starvla_protocol_eval(
    policy_dir: Path, out: Path, monkeypatch: pytest.MonkeyPatch, horizon: int, episodes: int
) -> np.ndarray:
    """``plug-vla eval <policy_dir> sim=libero`` (two chunks per episode) with the policy directory's own
    sim protocol; checks everything StarVLA's client does and returns the executed actions."""
    import json

    from PIL import Image

    from plug_vla.cli.main import main
    from plug_vla.compose.policy import VLAPolicy
    from plug_vla.evaluation.evaluate import checkpoint_label
    from plug_vla.sims.libero import LiberoEnv

    calls: list[dict[str, Any]] = []
    executed: list[np.ndarray] = []
    last: dict[str, Any] = {}
    real_observe, real_step, real_chunk = LiberoEnv._observe, LiberoEnv.step, VLAPolicy.predict_chunk

    def observe(self: LiberoEnv) -> dict[str, np.ndarray]:
        out = real_observe(self)
        last["agent"] = self.raw_obs["agentview_image"].copy()
        last["wrist"] = self.raw_obs["robot0_eye_in_hand_image"].copy()
        last["keys"] = sorted(out)
        return out

    def step(self: LiberoEnv, action: np.ndarray) -> Any:
        executed.append(np.asarray(action, dtype=np.float32).copy())
        return real_step(self, action)

    def predict_chunk(self: VLAPolicy, obs: Any, **kw: Any) -> Any:
        chunk = real_chunk(self, obs, **kw)
        raw = self.embodiment.decode(chunk)[0]  # the policy's chunk in its data's convention
        calls.append({**last, "obs": obs, "actions": raw, "at": len(executed)})
        return chunk

    monkeypatch.setattr(LiberoEnv, "_observe", observe)
    monkeypatch.setattr(LiberoEnv, "step", step)
    monkeypatch.setattr(VLAPolicy, "predict_chunk", predict_chunk)

    steps = 2 * horizon
    args = ["eval", str(policy_dir), "sim=libero", "task_ids=[8]", f"max_steps={steps}"]
    rc = main([*args, f"episodes={episodes}", "video=false", f"out={out}"])
    assert rc == 0
    assert len(executed) == episodes * steps
    # one request per chunk, each chunk executed whole (open loop)
    assert [c["at"] for c in calls] == [e * steps + k * horizon for e in range(episodes) for k in range(2)]

    for c in calls:
        obs = c["obs"]
        assert "observation.state" not in c["keys"]  # the sim sends no state
        assert tuple(obs.state.shape) == (1, 0)  # and the policy reads none
        for slot, raw in (("image", c["agent"]), ("wrist_image", c["wrist"])):
            assert raw.shape == (256, 256, 3)  # LIBERO rendered at 256 px
            want = np.asarray(Image.fromarray(raw[::-1, ::-1]).resize((224, 224), Image.BILINEAR))
            got = obs.images[slot][0].permute(1, 2, 0).numpy()
            np.testing.assert_array_equal(got, want)  # rotated 180 degrees, then PIL bilinear to 224

    acts = np.stack(executed)
    chunks = np.concatenate([c["actions"] for c in calls])  # the policy's chunks, dataset convention
    np.testing.assert_array_equal(acts[:, :6], chunks[:, :6])  # the arm as predicted
    np.testing.assert_array_equal(acts[:, 6], 1.0 - 2.0 * (chunks[:, 6] > 0.5))  # StarVLA's binarization
    where = out / "libero_goal" / checkpoint_label(policy_dir)  # <out>/<suite>/<checkpoint>
    assert json.loads((where / "summary.json").read_text())["n"] == episodes
    eps = sorted(json.loads(p.read_text())["init_state"] for p in (where / "episodes").glob("*.json"))
    assert eps == list(range(episodes))  # the official init_states[episode]
    return acts


def test_eval_runs_starvlas_protocol(
    protocol_policy_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    acts = run_starvla_protocol_eval(protocol_policy_dir, tmp_path / "eval", monkeypatch, H, episodes=2)
    assert set(np.unique(acts[:, 6]).tolist()) <= {-1.0, 1.0}


def test_protocol_refuses_another_render_size() -> None:
    from plug_vla.core.config import ConfigError
    from plug_vla.sims.libero import LiberoEnv, LiberoEnvConfig

    with pytest.raises(ConfigError, match="renders at 256"):
        LiberoEnv(LiberoEnvConfig(protocol="starvla", image_size=128))
