"""Fixtures of the server tests: a tiny real policy, a served subprocess, openpi-client's own venv."""

from __future__ import annotations

import contextlib
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
OPENPI_VENV = REPO / ".cache" / "openpi-client-venv"  # .cache/ is git-ignored; reused across runs
# openpi-client 0.1.2 imports typing_extensions without declaring it: installed alongside. scripts/setup.sh
# builds this venv (OPENPI_REQ there, in step with this); nothing is fetched while the tests run
OPENPI_CLIENT = ("openpi-client==0.1.2", "typing_extensions")

TINY_RECIPE: dict[str, Any] = {
    "backbone": {"name": "timm", "preset": "tiny"},
    "head": {"name": "oft", "preset": "tiny", "horizon": 4},
    "embodiment": {"name": "demo_arm", "image_size": 32},
}


def synthetic_stats(state_dim: int = 10, action_dim: int = 4) -> dict[str, dict[str, list[float]]]:
    """Stats in LeRobot's meta/stats.json layout (per key: mean/std/min/max/q01/q99/count)."""
    rng = np.random.default_rng(7)

    def one(d: int, scale: float) -> dict[str, list[float]]:
        mean = rng.normal(0, scale, d)
        std = rng.uniform(0.1, 1.0, d) * scale
        return {
            "mean": mean.tolist(),
            "std": std.tolist(),
            "min": (mean - 3 * std).tolist(),
            "max": (mean + 3 * std).tolist(),
            "q01": (mean - 2 * std).tolist(),
            "q99": (mean + 2 * std).tolist(),
            "count": [1000],
        }

    return {"observation.state": one(state_dim, 0.5), "action": one(action_dim, 0.3)}


def make_obs(embodiment: Any, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One raw observation in the embodiment's dataset keys (HWC uint8 images, float32 state)."""
    obs: dict[str, np.ndarray] = {}
    for c in embodiment.cameras():
        ch, h, w = c.shape
        obs[c.key] = rng.integers(0, 256, (h, w, ch), dtype=np.uint8)
    dims: dict[str, int] = {}
    for k in embodiment.state_keys():
        dims[k.key] = max(dims.get(k.key, 0), k.start + k.dim)
    for key, d in dims.items():
        obs[key] = rng.normal(0, 0.5, d).astype(np.float32)
    return obs


@pytest.fixture(scope="session")
def tiny_policy_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real registry-built policy (timm tiny + oft tiny on demo_arm at 32 px), saved as a policy directory."""
    import torch

    from plug_vla.compose.build import build_policy

    torch.manual_seed(0)
    policy = build_policy(TINY_RECIPE, stats=synthetic_stats())
    return policy.save_policy_dir(tmp_path_factory.mktemp("serve") / "tiny_policy")


@pytest.fixture(scope="session")
def tiny_policy(tiny_policy_dir: Path) -> Any:
    import torch

    from plug_vla.compose.policy import VLAPolicy

    torch.set_num_threads(1)
    return VLAPolicy.from_dir(tiny_policy_dir)


@pytest.fixture(scope="session")
def served_policy_dir(tiny_policy_dir: Path) -> Path:
    """The policy the server tests serve. Parity and protocol need no trained quality, so the serve
    package's own tiny policy; the success-parity check on the trained demo policy (issue 6) will use
    tests/conftest.py's ``demo_policy_dir`` once the demo recipe is tuned."""
    return tiny_policy_dir


class WrappedPolicy:
    """A served policy's stand-in that delegates to the real one (what PolicyServer reads of it:
    embodiment, head, backbone); subclasses change ``predict_action`` to inject a fault. It has no
    ``predict_actions`` unless a subclass adds one, so the server runs it a request at a time."""

    def __init__(self, policy: Any) -> None:
        self.policy, self.embodiment, self.head, self.backbone = (
            policy,
            policy.embodiment,
            policy.head,
            policy.backbone,
        )


@dataclass
class ServeProcess:
    proc: subprocess.Popen[str]
    host: str
    port: int
    lines: list[str]

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def wait_for(self, text: str, timeout: float = 30.0) -> str:
        """The first log line holding ``text``: lines after the ready line arrive a moment later."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if text in line:
                    return line
            time.sleep(0.05)
        raise AssertionError(f"no log line with {text!r} in {timeout} s:\n" + "\n".join(self.lines[-40:]))


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if "proxy" not in k.lower()}
    env["PYTHONUNBUFFERED"] = "1"
    return env


@contextlib.contextmanager
def start_serve(policy_dir: Path, *extra: str) -> Iterator[ServeProcess]:
    """``plug-vla serve <dir> --port 0`` as a real subprocess, ready once it prints its address."""
    cmd = [sys.executable, "-m", "plug_vla.cli", "serve", str(policy_dir), "--port", "0", "--torch-threads", "1",
           *extra]  # fmt: skip
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_clean_env(), cwd=str(REPO)
    )
    lines: list[str] = []
    q: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))
            q.put(line)
        q.put(None)

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + 300
    host = port = None
    while time.monotonic() < deadline:
        try:
            line = q.get(timeout=1.0)
        except queue.Empty:
            continue
        if line is None:
            break
        if line.startswith("server listening on "):
            addr = line.split("server listening on ", 1)[1].split()[0]
            host, _, p = addr.rpartition(":")
            port = int(p)
            break
    if port is None:
        proc.kill()
        pytest.fail("plug-vla serve did not start:\n" + "\n".join(lines[-40:]))
    try:
        yield ServeProcess(proc, str(host), port, lines)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture(scope="session")
def serve_process(served_policy_dir: Path) -> Iterator[ServeProcess]:
    with start_serve(served_policy_dir) as sp:
        yield sp


@pytest.fixture(scope="session")
def openpi_python() -> Path:
    """Python of the venv holding openpi-client from PyPI (it pins numpy < 2, hence a venv of its own),
    built by scripts/setup.sh. Missing: a skip naming it, a failure under PLUG_VLA_REQUIRE_ALL=1."""
    from tests.conftest import missing

    py = OPENPI_VENV / "bin" / "python"
    ready = OPENPI_VENV / ".plug_vla_ready"
    if py.exists() and ready.exists() and ready.read_text().split() == list(OPENPI_CLIENT):
        return py
    pytest.skip(
        missing(f"the openpi-client venv ({' '.join(OPENPI_CLIENT)}) in {OPENPI_VENV}: run scripts/setup.sh")
    )


def run_openpi(py: Path, script: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """Run ``script`` in the openpi-client venv (a clean interpreter that cannot import plug_vla)."""
    return subprocess.run(
        [str(py), "-c", script, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=_clean_env(),
        cwd="/",
    )
