"""Requests of several connections that wait together run as one forward pass (issue 22).

One ``plug-vla serve`` subprocess for the whole file (its imports cost 10-20 s here). Its
``--batch-wait-ms`` is long, so a batch closes only once every open connection has a request queued
(``PolicyServer._others_may_send``): the batch sizes the test reads in the log are deterministic, and a
lone client still never waits (``test_lone_client_does_not_wait``).
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from plug_vla.serve import starvla
from plug_vla.serve.client import RemoteError, RemotePolicy, open_websocket
from plug_vla.serve.protocol import packb, unpackb
from plug_vla.serve.server import PolicyServer, ServerConfig
from tests.serve.conftest import ServeProcess, WrappedPolicy, make_obs, start_serve, synthetic_stats

WAIT_MS = 8000  # far above any thread start-up skew: requests sent together always batch together
PROMPTS = ("pick up the red cube", "pick up the blue cube", "pick", "put the cube down")
OK_LINE = re.compile(r"conn (\d+) req (\d+) ok: .* batch (\d+)")


@pytest.fixture(scope="module")
def served(tiny_policy_dir: Path) -> Iterator[ServeProcess]:
    with start_serve(tiny_policy_dir, "--max-batch", "8", "--batch-wait-ms", str(WAIT_MS)) as sp:
        yield sp


def _batches_after(sp: ServeProcess, start: int, n: int, timeout: float = 20.0) -> list[int]:
    """The batch sizes of the first ``n`` answered requests logged after line ``start``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = [int(m.group(3)) for line in sp.lines[start:] if (m := OK_LINE.search(line))]
        if len(got) >= n:
            return got
        time.sleep(0.05)
    raise AssertionError("missing ok lines:\n" + "\n".join(sp.lines[start:]))


def _together(fns: list[Any]) -> list[Any]:
    """Run each callable in its own thread, released at once; their results (or exceptions)."""
    out: list[Any] = [None] * len(fns)
    gate = threading.Barrier(len(fns))

    def run(i: int) -> None:
        gate.wait()
        try:
            out[i] = fns[i]()
        except Exception as e:
            out[i] = e

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(fns))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    return out


def test_concurrent_clients_share_one_forward(served: ServeProcess, tiny_policy: Any) -> None:
    """Four openpi-style clients, a StarVLA client with two examples and a client whose first request is
    malformed: the good requests are one batch of 7, each reply is that observation's own chunk, and
    the malformed request gets its own error without failing the others."""
    emb = tiny_policy.embodiment
    rng = np.random.default_rng(22)
    obs = [make_obs(emb, rng) for _ in range(4)]
    examples = [
        {"image": [o[c.key] for c in emb.cameras()], "lang": p, "state": o["observation.state"]}
        for o, p in zip([make_obs(emb, rng), make_obs(emb, rng)], PROMPTS[2:], strict=True)
    ]
    fixer = make_obs(emb, rng)
    clients = [RemotePolicy(served.url, timeout=60) for _ in range(5)]
    sv = open_websocket(served.url, max_size=None, open_timeout=30)
    unpackb(sv.recv(timeout=30))  # the metadata frame
    start = len(served.lines)

    def malformed_then_good() -> tuple[Exception | None, np.ndarray]:
        bad = {**fixer, "observation.images.front": np.zeros((5, 5, 2), np.uint8), "prompt": "x"}
        try:
            clients[4].infer(bad)
            err = None
        except RemoteError as e:
            err = e
        return err, clients[4].predict_action(fixer, PROMPTS[1])

    def starvla_request() -> Any:
        sv.send(packb({"examples": examples}))
        return unpackb(sv.recv(timeout=60))

    try:
        fns: list[Any] = [(lambda i=i: clients[i].predict_action(obs[i], PROMPTS[i])) for i in range(4)]
        got = _together([*fns, starvla_request, malformed_then_good])
    finally:
        for c in clients:
            c.close()
        sv.close()
    for i in range(4):
        assert isinstance(got[i], np.ndarray), got[i]
        np.testing.assert_allclose(got[i], tiny_policy.predict_action(obs[i], PROMPTS[i]), atol=1e-5)
    spec = PolicyServer(tiny_policy, ServerConfig(port=0)).spec  # the server's own example mapping
    want = np.stack([tiny_policy.predict_action(*starvla.prepare_example(spec, ex, i)) for i, ex in
                     enumerate(examples)])  # fmt: skip
    assert got[4]["status"] == "ok", got[4]
    np.testing.assert_allclose(got[4]["data"]["actions"], want, atol=1e-5)
    err, fixed = got[5]
    assert isinstance(err, RemoteError) and err.type == "bad_shape", err
    np.testing.assert_allclose(fixed, tiny_policy.predict_action(fixer, PROMPTS[1]), atol=1e-5)
    batches = _batches_after(served, start, 6)
    assert batches == [7] * 6, "\n".join(served.lines[start:])


def test_lone_client_does_not_wait(served: ServeProcess, tiny_policy: Any) -> None:
    """With the only open connection's request queued, the batch runs at once, not after the window."""
    obs = make_obs(tiny_policy.embodiment, np.random.default_rng(5))
    with RemotePolicy(served.url, timeout=60) as c:
        c.predict_action(obs, PROMPTS[0])  # warm
        t0 = time.monotonic()
        for _ in range(3):
            a = c.predict_action(obs, PROMPTS[0])
        per = (time.monotonic() - t0) / 3
    assert per < WAIT_MS / 1000 / 4, per
    np.testing.assert_allclose(a, tiny_policy.predict_action(obs, PROMPTS[0]), atol=1e-5)


# -- in process: VLAPolicy.predict_actions, and a failing batched forward ------------------------------


@pytest.fixture(scope="module")
def flow_policy() -> Any:
    from plug_vla.compose.build import build_policy

    torch.manual_seed(1)
    recipe = {
        "backbone": {"name": "timm", "preset": "tiny"},
        "head": {"name": "flow", "preset": "tiny", "horizon": 4},
        "embodiment": {"name": "demo_arm", "image_size": 32},
    }
    policy = build_policy(recipe, stats=synthetic_stats())
    policy.eval()
    return policy


def _obs_set(policy: Any, n: int, seed: int) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [make_obs(policy.embodiment, rng) for _ in range(n)]


def test_predict_actions_equals_single_deterministic_head(tiny_policy: Any) -> None:
    """oft: each row of one batched forward is that observation's single-request chunk."""
    obs = _obs_set(tiny_policy, 3, 0)
    prompts = list(PROMPTS[:3])
    out = tiny_policy.predict_actions(obs, prompts)
    assert len(out) == 3
    singles = [tiny_policy.predict_action(o, p) for o, p in zip(obs, prompts, strict=True)]
    for a, b in zip(out, singles, strict=True):
        assert a.shape == b.shape == (4, 4)
        np.testing.assert_allclose(a, b, atol=1e-5)
    assert not np.allclose(singles[0], singles[1], atol=1e-3)  # rows that a swap would show
    with pytest.raises(ValueError, match="same keys"):
        tiny_policy.predict_actions([obs[0], {"observation.state": obs[1]["observation.state"]}], prompts[:2])


def test_predict_actions_flow_noise_is_per_request(flow_policy: Any) -> None:
    """flow: a row's result does not depend on the others in its batch. With the global RNG the rows get
    the noise that consecutive single calls would have drawn; with a generator per row, each row equals
    its single call with that generator, whatever else is in the batch."""
    obs = _obs_set(flow_policy, 4, 1)
    prompts = list(PROMPTS)
    torch.manual_seed(123)
    singles = [flow_policy.predict_action(o, p) for o, p in zip(obs, prompts, strict=True)]
    torch.manual_seed(123)
    batched = flow_policy.predict_actions(obs, prompts)
    for a, b in zip(batched, singles, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)

    def gen(seed: int) -> torch.Generator:
        return torch.Generator().manual_seed(seed)

    alone = flow_policy.predict_action(obs[0], prompts[0], generator=gen(7))
    for others in ([1, 2], [3]):
        rows = [0, *others]
        out = flow_policy.predict_actions(
            [obs[i] for i in rows], [prompts[i] for i in rows], generators=[gen(7 + i) for i in rows]
        )
        np.testing.assert_allclose(out[0], alone, atol=1e-5)
        for k, i in enumerate(rows[1:], 1):
            want = flow_policy.predict_action(obs[i], prompts[i], generator=gen(7 + i))
            np.testing.assert_allclose(out[k], want, atol=1e-5)
    other_noise = flow_policy.predict_action(obs[0], prompts[0], generator=gen(8))
    assert not np.allclose(alone, other_noise, atol=1e-3)  # the noise matters, so the test can fail


class _Recording(WrappedPolicy):
    """The tiny policy, recording batch sizes; a prompt of "explode" fails the forward it is in."""

    def __init__(self, policy: Any) -> None:
        super().__init__(policy)
        self.meta = getattr(policy, "meta", None)
        self.batches: list[int] = []

    def predict_action(self, raw: dict, prompt: str) -> np.ndarray:
        self.batches.append(1)
        if prompt == "explode":
            raise RuntimeError("CUDA out of memory (simulated)")
        return self.policy.predict_action(raw, prompt)

    def predict_actions(self, raws: list[dict], prompts: list[str]) -> list[np.ndarray]:
        self.batches.append(len(raws))
        if "explode" in prompts:
            raise RuntimeError("CUDA out of memory (simulated)")
        return self.policy.predict_actions(raws, prompts)


def test_failing_batch_is_isolated_and_filters_stay_per_connection(tiny_policy: Any) -> None:
    """A forward that fails for one request is run again one request at a time: only that request gets an
    error. Each connection's own filter (here: + its connection number) is applied to its own chunk."""
    made = iter(range(1, 100))

    def factory() -> Any:
        offset = float(next(made))
        return lambda actions, raw: actions + offset

    policy = _Recording(tiny_policy)
    cfg = ServerConfig(port=0, batch_wait_ms=WAIT_MS, torch_threads=1, log_requests=False)
    srv = PolicyServer(policy, cfg, safety_factory=factory).start_in_thread()
    obs = _obs_set(tiny_policy, 3, 2)
    prompts = [PROMPTS[0], "explode", PROMPTS[1]]
    clients = [RemotePolicy(srv.url, timeout=60) for _ in range(3)]  # connections 1, 2, 3 in order
    try:
        got = _together([(lambda i=i: clients[i].predict_action(obs[i], prompts[i])) for i in range(3)])
        assert policy.batches[0] == 3 and sorted(policy.batches[1:]) == [1, 1, 1], policy.batches
        assert isinstance(got[1], RemoteError) and got[1].type == "inference_error", got[1]
        for i in (0, 2):
            want = tiny_policy.predict_action(obs[i], prompts[i]) + (i + 1)
            np.testing.assert_allclose(got[i], want, atol=1e-5)
        policy.batches.clear()
        got = _together(
            [(lambda i=i: clients[i].predict_action(obs[i], PROMPTS[i])) for i in range(3)]
        )  # and the next batch is whole again
        assert policy.batches == [3], policy.batches
        for i in range(3):
            want = tiny_policy.predict_action(obs[i], PROMPTS[i]) + (i + 1)
            np.testing.assert_allclose(got[i], want, atol=1e-5)
    finally:
        for c in clients:
            c.close()
        srv.stop()


def test_max_batch_one_runs_alone(tiny_policy: Any) -> None:
    """``max_batch=1`` is the old server: every request its own ``predict_action``."""
    policy = _Recording(tiny_policy)
    cfg = ServerConfig(port=0, max_batch=1, batch_wait_ms=WAIT_MS, torch_threads=1, log_requests=False)
    srv = PolicyServer(policy, cfg).start_in_thread()
    obs = _obs_set(tiny_policy, 3, 3)
    clients = [RemotePolicy(srv.url, timeout=60) for _ in range(3)]
    try:
        got = _together([(lambda i=i: clients[i].predict_action(obs[i], PROMPTS[i])) for i in range(3)])
        assert policy.batches == [1, 1, 1]
        for i in range(3):
            np.testing.assert_allclose(got[i], tiny_policy.predict_action(obs[i], PROMPTS[i]), atol=1e-5)
    finally:
        for c in clients:
            c.close()
        srv.stop()
    with pytest.raises(ValueError, match="max_batch"):
        PolicyServer(tiny_policy, ServerConfig(port=0, max_batch=0))
