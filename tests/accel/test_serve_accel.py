"""The generic fast path through ``plug-vla serve --accel``, driven by openpi-client's own code (issue 22).

Why: ``tests/accel/test_generic.py`` checks the compiled chunk in process; this checks what a robot
gets. One real ``plug-vla serve <tiny policy> --accel mode=compile --accel backend=aot_eager``
subprocess for the file; openpi-client (its own venv, see ``tests/serve/conftest.py``) sends a few
observations, and each reply must equal the eager in-process ``predict_action`` chunk of the same
observation (float32, atol 1e-5). The tiny policy's OFT head is a deterministic regression (no
noise), so the two processes need no shared seed. An equality test alone would also pass if the
server never compiled anything, so the server runs with ``TORCH_LOGS=dynamo``: every part the accel
report names as compiled must show up as a frame dynamo traced in the server's log.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import tests.serve.conftest as serve_conftest
from tests.serve.conftest import ServeProcess, make_obs, run_openpi, start_serve

# the server tests' own fixtures: the openpi-client venv's python (a skip when it is missing), and their
# tiny policy (timm tiny + OFT tiny, random init, demo_arm at 32 px) over tests/conftest.py's CLI-trained
# one: that one (96 px, FiLM stem) needs a training run first, and compiled it differs from eager by
# about 2e-5 in process already (rtol 0), beyond this check's 1e-5
openpi_python = serve_conftest.openpi_python
tiny_policy_dir = serve_conftest.tiny_policy_dir

PROMPTS = ("pick up the red cube", "pick up the blue cube", "lift the green block")
# "accel:   head.decode [OFTHead.predict]: compile", as accelerate() echoes apply_accel's report
PART_LINE = re.compile(r"^accel:\s+(\S+) \[\w+\.\w+\]: (\w+)")
TRACED = re.compile(r"\[(\d+)/\d+\] Step 1: torchdynamo start tracing ")  # TORCH_LOGS=dynamo, one per frame

OPENPI_INFER = r"""
import sys
import numpy as np
from openpi_client import websocket_client_policy

url, folder, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
client = websocket_client_policy.WebsocketClientPolicy(host=url)
for i in range(n):
    with np.load(f"{folder}/obs_{i}.npz", allow_pickle=False) as f:
        obs = {k: f[k] for k in f.files}
    obs["prompt"] = str(obs.pop("prompt"))
    out = client.infer(obs)
    np.save(f"{folder}/actions_{i}.npy", out["actions"], allow_pickle=False)
print("SENT", n)
"""


@pytest.fixture(scope="module")
def served(tiny_policy_dir: Path) -> Iterator[ServeProcess]:
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TORCH_LOGS", "dynamo")  # INFO: "torchdynamo start tracing <method> ..." per compiled frame
        with start_serve(tiny_policy_dir, "--accel", "mode=compile", "--accel", "backend=aot_eager") as sp:
            yield sp


@pytest.fixture(scope="module")
def eager_policy(tiny_policy_dir: Path) -> Iterator[Any]:
    import torch

    from plug_vla.compose.policy import VLAPolicy

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the server's --torch-threads 1: the same reduction order
    yield VLAPolicy.from_dir(tiny_policy_dir).eval()
    torch.set_num_threads(threads)


def test_served_compiled_chunk_equals_eager_predict_action(
    served: ServeProcess, eager_policy: Any, openpi_python: Path, tmp_path: Path
) -> None:
    from plug_vla.accel.generic import MARK

    # what apply_accel reported, as `plug-vla serve` echoes it before it listens
    log = "\n".join(served.lines)
    assert "accel: mode=compile -> compile on cpu (backend aot_eager)" in served.lines, log
    parts = {m.group(1): m.group(2) for line in served.lines if (m := PART_LINE.match(line))}
    assert {"backbone.vision", "backbone.text", "head.decode"} <= set(parts), log
    assert set(parts.values()) == {"compile"}, log
    wrapped = [m for m in eager_policy.modules() for v in vars(m).values() if hasattr(v, MARK)]
    assert wrapped == []  # the reference is the eager modules

    rng = np.random.default_rng(31)
    observations = [make_obs(eager_policy.embodiment, rng) for _ in PROMPTS]
    sends = [*zip(observations, PROMPTS, strict=True), (observations[0], PROMPTS[0])]  # the last one: again
    for i, (obs, prompt) in enumerate(sends):
        np.savez(tmp_path / f"obs_{i}.npz", **obs, prompt=np.asarray(prompt))
    r = run_openpi(openpi_python, OPENPI_INFER, served.url, str(tmp_path), str(len(sends)), timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr + "\n".join(served.lines[-40:])
    assert f"SENT {len(sends)}" in r.stdout

    h, d = eager_policy.head.horizon, eager_policy.embodiment.raw_action_dim
    for i, (obs, prompt) in enumerate(sends):
        got = np.load(tmp_path / f"actions_{i}.npy", allow_pickle=False)
        want = eager_policy.predict_action(obs, prompt)
        assert got.shape == want.shape == (h, d) and got.dtype == np.float32
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5, err_msg=f"observation {i} ({prompt!r})")

    # the replies came from dynamo's code: at least one traced frame per compiled part (a wrapper that
    # called the eager method, or none installed, traces nothing). Frames, not method names: BertModel's
    # forward is traced as transformers' decorator ("wrapper")
    deadline = time.monotonic() + 10  # the server's log lines arrive through a pipe
    while len(frames := {m.group(1) for line in served.lines if (m := TRACED.search(line))}) < len(parts):
        if time.monotonic() > deadline:
            trace = [line for line in served.lines if "accel" in line or "torchdynamo" in line]
            raise AssertionError(f"{len(frames)} frames traced for {len(parts)} parts:\n" + "\n".join(trace))
        time.sleep(0.1)
    assert served.proc.poll() is None
