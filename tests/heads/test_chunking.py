"""Chunk execution: replanning, temporal ensembling, real-time chunking, and the jerk metric.

The RTC test trains a tiny flow head on windows of smooth 2-D trajectories whose state is only the
current position, so the velocity is ambiguous and independent chunks disagree; it then runs the
head closed-loop with and without RTC and reports jerk at the chunk boundaries.
"""

from __future__ import annotations

import math

import pytest
import torch

from plug_vla.core.contracts import ActionTarget, Features
from plug_vla.heads.base import HeadSpec
from plug_vla.heads.chunking import (
    ChunkExecution,
    ChunkExecutor,
    ensemble_weights,
    jerk,
    jerk_report,
    rtc_weights,
)
from plug_vla.heads.flow import FlowHead
from tests.heads.kit import build_head, gen, make_obs

# -- pure functions ---------------------------------------------------------------------------------


def test_jerk_of_polynomials() -> None:
    t = torch.arange(20, dtype=torch.float64).view(1, -1, 1)
    for p in (torch.ones_like(t), t, t**2):
        assert jerk(p) == pytest.approx(0.0, abs=1e-18)
    assert jerk(t**3) == pytest.approx(36.0)  # third difference of t^3 is 6 everywhere
    assert jerk(t**3, dt=0.5) == pytest.approx(36.0 * 64)


def test_jerk_report_separates_boundaries() -> None:
    x = torch.zeros(1, 12, 1)
    x[:, 6:] = 1.0  # a step at t=6: only windows t=3..5 see it
    rep = jerk_report(x, [6])
    assert rep["interior"] == 0.0 and rep["boundary"] > 0.0


def test_rtc_weights_shape() -> None:
    w = rtc_weights(10, overlap=6, delay=2, schedule="exp")
    assert w[:2].tolist() == [1.0, 1.0]
    assert (w[6:] == 0).all() and (w[2:6] > 0).all() and (w[2:6] < 1).all()
    assert (w[1:] <= w[:-1]).all()
    lin = rtc_weights(10, overlap=6, delay=2, schedule="linear")
    assert (lin[2:6] >= w[2:6]).all()
    assert rtc_weights(10, 6, 0, "ones").tolist() == [1.0] * 6 + [0.0] * 4


def test_ensemble_weights() -> None:
    w = ensemble_weights(4, 0.5)
    assert float(w.sum()) == pytest.approx(1.0) and (w[:-1] > w[1:]).all()  # oldest counts most


def test_replan_runs_k_actions_then_replans() -> None:
    calls: list[int] = []

    def predict(obs: int, prefix: torch.Tensor | None, weights: torch.Tensor | None) -> torch.Tensor:
        calls.append(obs)
        return (100 * obs + torch.arange(8, dtype=torch.float32)).view(1, 8, 1)

    ex = ChunkExecutor(predict, horizon=8, execute=3)
    out = [float(ex(t)) for t in range(7)]
    assert calls == [0, 3, 6] and ex.boundaries == [3, 6]
    assert out == [0, 1, 2, 300, 301, 302, 600]
    ex = ChunkExecutor(predict, horizon=8, execute=3, delay=1)
    calls.clear()
    out = [float(ex(t)) for t in range(5)]
    assert out == [0, 1, 2, 3, 301]  # the old chunk's action 3 runs while the new one is computed
    assert ex.boundaries == [4]


def test_ensemble_of_identical_chunks_is_that_chunk() -> None:
    chunk = torch.arange(8, dtype=torch.float32).view(1, 8, 1)
    ex = ChunkExecutor(lambda o, p, w: chunk.roll(-o, 1), horizon=8, execute=1, mode="ensemble")
    out = [float(ex(t)) for t in range(5)]  # chunk predicted at t starts at action t: all agree
    assert out == [0, 1, 2, 3, 4]


def distinct_chunks(n: int, horizon: int, dim: int) -> list[torch.Tensor]:
    """n chunks (1, H, D) whose every value differs, so any other weighting gives another number."""
    g = gen(5)
    return [torch.randn(1, horizon, dim, generator=g, dtype=torch.float64) for _ in range(n)]


@pytest.mark.parametrize(("execute", "decay"), [(1, 0.5), (2, 0.3), (1, 0.0)])
def test_ensemble_matches_act_formula_on_distinct_chunks(execute: int, decay: float) -> None:
    """ACT's temporal ensembling written out: at step t, every chunk c_s predicted at step s with
    t - s < H contributes c_s[t - s] with weight exp(-decay * i), i = 0 for the OLDEST such chunk,
    the weights normalized to sum 1. decay = 0 is the plain mean."""
    h, d, steps = 4, 3, 11
    chunks = distinct_chunks(steps, h, d)
    starts: list[int] = []

    def predict(t: int, prefix: torch.Tensor | None, weights: torch.Tensor | None) -> torch.Tensor:
        assert prefix is None and weights is None  # ensembling never inpaints
        starts.append(t)
        return chunks[t]

    ex = ChunkExecution(mode="ensemble", execute=execute, ensemble_decay=decay).executor(predict, h)
    for t in range(steps):
        got = ex(t)
        cover = [s for s in range(0, t + 1, execute) if t - s < h]  # oldest first
        num = sum(math.exp(-decay * i) * chunks[s][0, t - s] for i, s in enumerate(cover))
        den = sum(math.exp(-decay * i) for i in range(len(cover)))
        torch.testing.assert_close(got[0], num / den, rtol=1e-12, atol=1e-12)
    assert starts == list(range(0, steps, execute))
    # a hand-checked step: t = 2, execute 1, decay 0.5 averages c0[2], c1[1], c2[0] with 1, e^-.5, e^-1
    if (execute, decay) == (1, 0.5):
        ex.reset()
        outs = [ex(t) for t in range(3)]
        w = torch.tensor([1.0, math.exp(-0.5), math.exp(-1.0)], dtype=torch.float64)
        ref = (w[0] * chunks[0][0, 2] + w[1] * chunks[1][0, 1] + w[2] * chunks[2][0, 0]) / w.sum()
        torch.testing.assert_close(outs[2][0], ref, rtol=1e-12, atol=1e-12)
        assert not torch.allclose(outs[2][0], chunks[2][0, 0]) and not torch.allclose(
            outs[2][0], chunks[0][0, 2]
        )


def test_rtc_hands_the_unexecuted_tail_and_the_rtc_weights_to_the_head() -> None:
    """RTC mode: after k executed actions the head gets the old chunk's actions k.. at the front
    of ``prefix_actions`` (zeros after), ``rtc_weights(H, H - k, delay)``; the delay steps run
    from the old chunk; replan mode hands nothing."""
    h, k, delay = 6, 3, 1
    chunks = distinct_chunks(4, h, 2)
    seen: list[tuple[torch.Tensor | None, torch.Tensor | None]] = []

    def predict(t: int, prefix: torch.Tensor | None, weights: torch.Tensor | None) -> torch.Tensor:
        seen.append((prefix, weights))
        return chunks[len(seen) - 1]

    ex = ChunkExecution(mode="rtc", execute=k, delay=delay).executor(predict, h)
    out = [ex(t) for t in range(7)]
    assert len(seen) == 3 and seen[0] == (None, None)
    prefix, weights = seen[1]
    assert prefix is not None and weights is not None
    torch.testing.assert_close(prefix[:, : h - k], chunks[0][:, k:], rtol=0, atol=0)
    assert bool((prefix[:, h - k :] == 0).all())
    torch.testing.assert_close(weights, rtc_weights(h, h - k, delay, "exp"), rtol=0, atol=0)
    # executed: c0[0..2]; then k actions of the new chunk, its first replaced by c0[3] (it ran while
    # c1 was computed): c0[3], c1[1], c1[2]; then c2's first is replaced by c1[3]
    expect = [chunks[0][:, 0], chunks[0][:, 1], chunks[0][:, 2], chunks[0][:, 3], chunks[1][:, 1]]
    expect += [chunks[1][:, 2], chunks[1][:, 3]]
    for got, want in zip(out, expect, strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    seen.clear()
    ex = ChunkExecution(mode="replan", execute=k).executor(predict, h)
    for t in range(5):
        ex(t)
    assert seen[1] == (None, None)


def test_chunk_execution_option_defaults_and_errors() -> None:
    assert ChunkExecution().steps(8) == 8
    assert ChunkExecution(mode="ensemble").steps(8) == 1
    assert ChunkExecution(mode="rtc").steps(8) == 4
    assert ChunkExecution(execute=3).steps(8) == 3
    with pytest.raises(ValueError, match="chunking.mode"):
        ChunkExecution(mode="average")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="chunking.delay"):
        ChunkExecution(mode="ensemble", delay=1)
    with pytest.raises(ValueError, match="horizon"):
        ChunkExecution(execute=6, delay=3).steps(8)
    assert "exp(-0.5 i)" in ChunkExecution(mode="ensemble", ensemble_decay=0.5).describe(8)


# -- real-time chunking on a trained tiny flow head ---------------------------------------------------
SPEC2 = HeadSpec(feature_dim=32, action_dim=2, state_dim=2)
H, K, DELAY = 8, 4, 1


def trajectories(n: int, length: int, seed: int) -> torch.Tensor:
    """(n, length, 2) smooth paths: two sinusoids per dim with periods of 16-48 steps."""
    g = gen(seed)
    t = torch.arange(length, dtype=torch.float32).view(1, -1, 1, 1)
    amp = 0.25 + 0.25 * torch.rand(n, 1, 2, 2, generator=g)
    period = 16 + 32 * torch.rand(n, 1, 2, 2, generator=g)
    phase = 2 * math.pi * torch.rand(n, 1, 2, 2, generator=g)
    return (amp * torch.sin(2 * math.pi * t / period + phase)).sum(-1)


def windows(batch: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """State = position now, actions = the next H positions (the velocity is not observed)."""
    path = trajectories(batch, H + 1, seed)
    return path[:, 0], path[:, 1:]


def constant_features(b: int) -> Features:
    tokens = torch.randn(1, 4, 32, generator=gen(0)).expand(b, -1, -1)
    return Features(tokens=tokens, mask=torch.ones(b, 4, dtype=torch.bool))


@pytest.fixture(scope="module")
def trained_flow() -> FlowHead:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    head = build_head("flow", spec=SPEC2, horizon=H)
    assert isinstance(head, FlowHead)
    opt = torch.optim.AdamW(head.parameters(), lr=2e-3)
    feats = constant_features(128)
    for step in range(400):
        state, actions = windows(128, seed=1000 + step)
        target = ActionTarget(actions=actions, is_pad=torch.zeros(128, H, dtype=torch.bool))
        opt.zero_grad()
        head.loss(feats, make_obs(128, SPEC2, state=state), target).loss.backward()
        opt.step()
    return head.eval()


def rollout(head: FlowHead, mode: str, steps: int = 64, b: int = 16) -> ChunkExecutor:
    g = gen(42)
    feats = constant_features(b)

    def predict(
        state: torch.Tensor, prefix: torch.Tensor | None, weights: torch.Tensor | None
    ) -> torch.Tensor:
        obs = make_obs(b, SPEC2, state=state)
        return head.sample(feats, obs, generator=g, prefix_actions=prefix, prefix_weights=weights).actions

    ex = ChunkExecutor(predict, horizon=H, execute=K, mode=mode, delay=0 if mode == "ensemble" else DELAY)  # type: ignore[arg-type]
    state = trajectories(b, 1, seed=7)[:, 0]
    for _ in range(steps):
        state = ex(state)  # position control: the next state is the commanded position
    return ex


def test_rtc_makes_consecutive_chunks_agree_and_lowers_boundary_jerk(trained_flow: FlowHead) -> None:
    plain = rollout(trained_flow, "replan")
    rtc = rollout(trained_flow, "rtc")
    ens = rollout(trained_flow, "ensemble")
    w = rtc_weights(H, H - K, DELAY)
    rep = {
        m: jerk_report(ex.trajectory(), ex.boundaries)
        for m, ex in (("replan", plain), ("rtc", rtc), ("ensemble", ens))
    }
    fmt = lambda t: " ".join(f"{float(v):.4f}" for v in t)  # noqa: E731
    print(
        f"\nflow tiny, H={H} execute={K} delay={DELAY}, RTC weights over the overlap [{fmt(w[: H - K])}]\n"
        f"  |prev - new| per overlap step: replan [{fmt(plain.overlap_profile())}] RTC [{fmt(rtc.overlap_profile())}]\n"
        f"  weighted overlap MAE: replan {plain.overlap_error(w):.4f} RTC {rtc.overlap_error(w):.4f}\n"
        + "\n".join(
            f"  jerk {m:8s} boundary {r['boundary']:.5f} interior {r['interior']:.5f} all {r['all']:.5f}"
            for m, r in rep.items()
        )
    )
    # tolerance: weight-1 (delay) steps land on the previous chunk within 1e-4 (checked before the
    # executor splices them in); every other overlap step is closer than with independent chunks,
    # and the RTC-weighted disagreement is under half of the independent one
    for left, new in rtc.overlaps:
        torch.testing.assert_close(new[:, :DELAY], left[:, :DELAY], rtol=0, atol=1e-4)
    assert (rtc.overlap_profile() <= plain.overlap_profile()).all()
    assert rtc.overlap_error(w) < 0.5 * plain.overlap_error(w)
    assert rep["rtc"]["boundary"] < 0.5 * rep["replan"]["boundary"]


def test_chunk_execution_from_recipe_and_command_line_options() -> None:
    from plug_vla.core.config import ConfigError

    assert ChunkExecution.from_options(None, replan_every=4) == ChunkExecution(execute=4)
    ens = ChunkExecution.from_options({"mode": "ensemble", "ensemble_decay": 0.2}, replan_every=4)
    assert ens == ChunkExecution(mode="ensemble", ensemble_decay=0.2) and ens.steps(8) == 1
    assert ChunkExecution.from_options({"mode": "rtc", "execute": 2}, replan_every=4).steps(8) == 2
    with pytest.raises(ConfigError, match="ensemble_dacay"):
        ChunkExecution.from_options({"ensemble_dacay": 0.1})
    with pytest.raises(ConfigError, match="chunking.delay"):
        ChunkExecution.from_options({"mode": "ensemble", "delay": 2})
