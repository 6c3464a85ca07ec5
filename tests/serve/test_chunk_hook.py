"""``plug-vla serve --chunking``: served replies stitched by the same chunk execution eval runs.

The expected actions are written out here from the policy's own chunks (computed in this process on
the same observations): ACT's weights exp(-m i), i = 0 for the oldest chunk, over every chunk that
covers the step.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from plug_vla.core.config import ConfigError
from plug_vla.heads.chunking import ChunkExecution
from plug_vla.serve.chunk_hook import ChunkStitch, chunk_factory
from plug_vla.serve.client import RemotePolicy
from tests.serve.conftest import make_obs, start_serve


def test_served_ensembling_is_acts_weighted_mean_of_distinct_chunks(
    tiny_policy_dir: Path, tiny_policy: Any
) -> None:
    decay, k = 0.5, 2
    h = int(tiny_policy.head.horizon)  # 4
    rng = np.random.default_rng(11)
    observations = [make_obs(tiny_policy.embodiment, rng) for _ in range(4)]
    chunks = [
        np.asarray(tiny_policy.predict_action(o, "pick the red cube"), np.float64) for o in observations
    ]
    assert np.abs(chunks[0][k:] - chunks[1][: h - k]).max() > 1e-4  # the chunks really differ
    chunking = (
        "--chunking",
        "mode=ensemble",
        "--chunking",
        f"execute={k}",
        "--chunking",
        f"ensemble_decay={decay}",
    )
    with start_serve(tiny_policy_dir, *chunking) as sp:
        sp.wait_for("temporal ensembling: a chunk every 2 of 4")
        client = RemotePolicy(sp.url)
        try:
            replies = [client.predict_action(o, "pick the red cube") for o in observations]
        finally:
            client.close()
    for r, got in enumerate(replies):
        assert got.shape == (k, chunks[0].shape[1])  # the K actions to run next, not the chunk
        for j in range(k):
            t = r * k + j
            cover = [c for c in range(r + 1) if t - c * k < h]  # chunk c starts at step c k; oldest first
            w = [math.exp(-decay * i) for i in range(len(cover))]
            want = sum(wi * chunks[c][t - c * k] for wi, c in zip(w, cover, strict=True)) / sum(w)
            np.testing.assert_allclose(got[j], want, rtol=1e-5, atol=1e-5)


def test_replan_with_delay_runs_the_old_chunks_actions_first() -> None:
    h, k, d = 6, 3, 1
    stitch = ChunkStitch(ChunkExecution(mode="replan", execute=k, delay=d), h)
    a = np.arange(h * 2, dtype=np.float32).reshape(h, 2)
    b = 100 + a
    np.testing.assert_array_equal(stitch(a, {}), a[:k])
    # the next reply: the old chunk's step k (it ran while b was computed), then b's steps d..k-1
    np.testing.assert_array_equal(stitch(b, {}), np.concatenate([a[k : k + d], b[d:k]]))


def test_serve_refuses_rtc_and_oversized_execute() -> None:
    with pytest.raises(ConfigError, match="mode=rtc"):
        chunk_factory(ChunkExecution(mode="rtc"), 8)  # no policy to run the executor around
    with pytest.raises(ConfigError, match="horizon"):
        chunk_factory(ChunkExecution(execute=9), 8)
    with pytest.raises(ConfigError, match="chunking.mdoe"):
        ChunkExecution.from_cli(["mdoe=ensemble"])
    assert chunk_factory(None, 8) is None  # no flag: whole chunks, as before


def test_served_rtc_inpaints_the_previous_replys_unexecuted_tail(tiny_policy: Any) -> None:
    """``--chunking mode=rtc``: the connection's executor runs the policy itself, so the second
    request's prediction gets the first chunk's unexecuted tail (taken back to model space) and the
    RTC weights, and each reply is the next ``execute`` actions."""
    import torch

    from plug_vla.serve.server import PolicyServer, ServerConfig

    h, k = int(tiny_policy.head.horizon), 2
    rng = np.random.default_rng(5)
    observations = [make_obs(tiny_policy.embodiment, rng) for _ in range(2)]
    whole = np.asarray(tiny_policy.predict_action(observations[0], "pick the red cube"))
    seen: list[dict[str, Any]] = []
    model_chunks: list[torch.Tensor] = []
    inner = tiny_policy.predict_chunk

    def predict_chunk(obs: Any, **kw: Any) -> Any:
        seen.append(kw)
        out = inner(obs, **kw)
        model_chunks.append(out.actions.clone())
        return out

    factory = chunk_factory(ChunkExecution(mode="rtc", execute=k), h, None, tiny_policy)
    tiny_policy.predict_chunk = predict_chunk  # type: ignore[method-assign]
    srv = PolicyServer(tiny_policy, ServerConfig(port=0), safety_factory=factory).start_in_thread()
    client = RemotePolicy(srv.url)
    try:
        replies = [client.predict_action(o, "pick the red cube") for o in observations]
    finally:
        client.close()
        srv.stop()
        del tiny_policy.predict_chunk
    assert [r.shape for r in replies] == [(k, whole.shape[1])] * 2
    np.testing.assert_allclose(replies[0], whole[:k], rtol=1e-5, atol=1e-6)  # no prefix on the first
    assert len(seen) == 2 and seen[0] == {}
    prefix, weights = seen[1]["prefix_actions"], seen[1]["prefix_weights"]
    torch.testing.assert_close(prefix[:, : h - k], model_chunks[0][:, k:], rtol=1e-4, atol=1e-4)
    assert float(weights[: h - k].min()) > 0 and float(weights[h - k :].abs().max()) == 0.0
