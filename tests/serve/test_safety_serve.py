"""plug_vla.serve.safety.SafetyFilter inside the server: bounds hold, chunks chain through the executed step."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from plug_vla.serve.protocol import packb
from plug_vla.serve.safety_hook import load_safety, safety_factory
from plug_vla.serve.server import PolicyServer, ServerConfig, ServerThread
from tests.conftest import run_cli
from tests.serve.conftest import WrappedPolicy, make_obs
from tests.serve.test_server import PROMPT, Conn

# demo_arm actions: EEF target xyz (m) + gripper in {-1, 1}
NODE: dict[str, Any] = {
    "lower": [0.25, -0.05, 0.05, -1.0], "upper": [0.35, 0.05, 0.25, 1.0],
    "max_velocity": [0.2, 0.2, 0.2, 0.0], "dt": 0.1, "velocity_dims": [0, 1, 2], "gripper_dims": [3],
    "watchdog_s": None, "executed_steps": 2,
}  # fmt: skip
STEP = 0.2 * 0.1


@pytest.fixture(scope="module")
def safe_server(tiny_policy: Any) -> Iterator[ServerThread]:
    srv = PolicyServer(
        tiny_policy, ServerConfig(port=0, torch_threads=1), safety_factory=safety_factory(NODE, 4)
    ).start_in_thread()
    yield srv
    srv.stop()


def test_served_chunks_obey_the_filter_and_match_it_in_process(
    safe_server: ServerThread, tiny_policy: Any
) -> None:
    from plug_vla.serve.safety import SafetyConfig, SafetyFilter

    rng = np.random.default_rng(9)
    observations = [make_obs(tiny_policy.embodiment, rng) for _ in range(4)]
    node = {k: v for k, v in NODE.items() if k != "executed_steps"}
    ref = SafetyFilter(SafetyConfig(dim=4, **node))
    c = Conn(safe_server.url)
    try:
        assert c.meta["safety_filter"] is True
        prev_executed = None
        for obs in observations:
            reply = c.ask(packb({**obs, "prompt": PROMPT}))
            a = reply["actions"]
            assert a.shape == (4, 4)
            assert (a >= np.array(NODE["lower"]) - 1e-6).all() and (a <= np.array(NODE["upper"]) + 1e-6).all()
            assert (np.abs(np.diff(a[:, :3], axis=0)) <= STEP + 1e-6).all()  # within the chunk
            if (
                prev_executed is not None
            ):  # the new chunk starts from the last executed step of the previous one
                assert (np.abs(a[0, :3] - prev_executed[:3]) <= STEP + 1e-6).all()
            prev_executed = a[NODE["executed_steps"] - 1]
            assert (
                isinstance(reply["safety"]["interventions"], dict) and reply["safety"]["rejected_steps"] == []
            )
            # the same filter, applied by hand to the in-process prediction, gives the same chunk
            raw = tiny_policy.predict_action(obs, PROMPT)
            res = ref.filter_chunk(raw.astype(np.float64))
            want = np.stack([r.action for r in res])
            ref.last = want[NODE["executed_steps"] - 1].copy()
            np.testing.assert_allclose(a, want, atol=1e-6)
    finally:
        c.close()


class _NaNPolicy(WrappedPolicy):
    """The tiny policy, except that the prompt 'nan' yields a chunk whose step 2 is NaN."""

    def predict_action(self, raw: dict, prompt: str) -> np.ndarray:
        a = self.policy.predict_action(raw, PROMPT)
        if prompt == "nan":
            a[2] = np.nan
        return a


def test_rejected_steps_are_held_and_nothing_unsafe_is_sent(tiny_policy: Any) -> None:
    obs = make_obs(tiny_policy.embodiment, np.random.default_rng(2))
    srv = PolicyServer(_NaNPolicy(tiny_policy), ServerConfig(port=0), safety_factory=safety_factory(NODE, 4))
    thread = srv.start_in_thread()
    try:
        c = Conn(thread.url)
        reply = c.ask(packb({**obs, "prompt": "nan"}))
        a = reply["actions"]
        assert np.isfinite(a).all() and reply["safety"]["rejected_steps"] == [2]
        assert reply["safety"]["interventions"]["nonfinite"] == 1
        np.testing.assert_array_equal(a[2], a[1])  # the last safe command is held
        c.close()
        # a fresh connection has nothing safe to hold yet: a NaN first step is an error, not a command
        c = Conn(thread.url)
        srv.policy = _FirstNaN(tiny_policy)
        err = c.ask(packb({**obs, "prompt": PROMPT}))
        assert err["error"]["type"] == "unsafe_action"
        srv.policy = _NaNPolicy(tiny_policy)
        assert c.ask(packb({**obs, "prompt": PROMPT}))["actions"].shape == (4, 4)  # and serving goes on
        c.close()
    finally:
        thread.stop()


class _FirstNaN(_NaNPolicy):
    def predict_action(self, raw: dict, prompt: str) -> np.ndarray:
        a = self.policy.predict_action(raw, PROMPT)
        a[0] = np.nan
        return a


def test_safety_config_errors_name_the_key(tiny_policy: Any, tmp_path: Path) -> None:
    from plug_vla.core.config import ConfigError

    with pytest.raises(ConfigError, match="lowr: unknown key for SafetyConfig"):
        safety_factory({"lowr": [0, 0, 0, 0]}, 4)
    with pytest.raises(ConfigError, match="safety.dim: 7"):
        safety_factory({"dim": 7}, 4)
    with pytest.raises(ConfigError, match="lower > upper"):
        safety_factory({"lower": [1, 1, 1, 1], "upper": [0, 0, 0, 0]}, 4)
    with pytest.raises(ConfigError, match="executed_steps"):
        safety_factory({"executed_steps": 0}, 4)
    spec = tmp_path / "safety.yaml"
    spec.write_text(
        "safety:\n  lower: [0.2, -0.1, 0.0, -1]\n  upper: [0.4, 0.1, 0.3, 1]\n  gripper_dims: [3]\n"
    )
    factory = load_safety(str(spec), tiny_policy)
    assert factory is not None and factory().filter.config.dim == 4
    assert load_safety(None, tiny_policy) is None
    assert load_safety("default", tiny_policy) is not None


def test_serve_cli_refuses_a_bad_safety_config(tiny_policy_dir: Path, tmp_path: Path) -> None:
    spec = tmp_path / "bad.yaml"
    spec.write_text("uper: [1, 1, 1, 1]\n")
    r = run_cli("serve", str(tiny_policy_dir), "--port", "0", "--safety", str(spec), timeout=300)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "safety.uper: unknown key for SafetyConfig" in r.stderr and "upper" in r.stderr
    assert "server listening" not in r.stdout
