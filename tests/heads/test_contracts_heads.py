"""Contract tests over every registered head, built from its ``tiny`` preset on random Features."""

from __future__ import annotations

import importlib

import pytest
import torch

from plug_vla.core.contracts import ActionChunk, HeadLoss
from plug_vla.core.registry import HEADS
from plug_vla.heads.base import Head
from tests.heads.kit import SPEC, build_head, gen, make_features, make_obs, make_target

NAMES = HEADS.names()
B = 3


@pytest.mark.parametrize("name", NAMES)
def test_head_declares_its_contract(name: str) -> None:
    cls = HEADS.get(name)
    assert issubclass(cls, Head)
    assert hasattr(cls.Config, "__dataclass_fields__") and "horizon" in cls.Config.__dataclass_fields__
    presets = importlib.import_module(cls.__module__).PRESETS
    assert "tiny" in presets and len(presets) >= 2, "a tiny preset for tests plus published sizes"
    head = build_head(name)
    assert head.horizon == head.config.horizon > 0


@pytest.mark.parametrize("name", NAMES)
def test_loss_is_finite_and_reaches_the_features(name: str) -> None:
    head = build_head(name)
    head.train()
    feats = make_features(B, requires_grad=True)
    out = head.loss(feats, make_obs(B), make_target(B, head.horizon))
    assert isinstance(out, HeadLoss)
    assert out.loss.ndim == 0 and torch.isfinite(out.loss)
    out.loss.backward()
    assert feats.tokens.grad is not None, "no gradient reached Features.tokens"
    assert torch.isfinite(feats.tokens.grad).all() and feats.tokens.grad.abs().sum() > 0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())


@pytest.mark.parametrize("name", NAMES)
def test_sample_shapes(name: str) -> None:
    head = build_head(name).eval()
    chunk = head.sample(make_features(B), make_obs(B), generator=gen(0))
    assert isinstance(chunk, ActionChunk)
    assert tuple(chunk.actions.shape) == (B, head.horizon, SPEC.action_dim)
    assert torch.isfinite(chunk.actions).all()
    if chunk.valid is not None:
        assert chunk.valid.dtype == torch.bool and tuple(chunk.valid.shape) == (B,)


@pytest.mark.parametrize("name", NAMES)
def test_sampling_is_reproducible(name: str) -> None:
    head = build_head(name).eval()
    feats, obs = make_features(B), make_obs(B)
    a = head.sample(feats, obs, generator=gen(7)).actions
    b = head.sample(feats, obs, generator=gen(7)).actions
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    noise = torch.randn(B, head.horizon, SPEC.action_dim, generator=gen(8))
    c = head.sample(feats, obs, noise=noise.clone()).actions
    d = head.sample(feats, obs, noise=noise.clone()).actions
    torch.testing.assert_close(c, d, rtol=0, atol=0)


@pytest.mark.parametrize("name", NAMES)
def test_seeded_build_and_loss_are_reproducible(name: str) -> None:
    """Same seed: same weights and (under the same RNG seed) the same loss and gradients; another
    seed: other weights."""
    a, b = build_head(name, seed=3), build_head(name, seed=3)
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    other = build_head(name, seed=4).state_dict()
    assert any(not torch.equal(sa[k], other[k]) for k in sa if sa[k].is_floating_point())
    feats, obs, target = make_features(B), make_obs(B), make_target(B, a.horizon)
    losses, grads = [], []
    for head in (a.train(), b.train()):
        torch.manual_seed(11)  # flow heads draw noise and timesteps from the global RNG
        loss = head.loss(feats, obs, target).loss
        loss.backward()
        losses.append(loss.detach())
        grads.append([p.grad.clone() for p in head.parameters() if p.grad is not None])
    torch.testing.assert_close(losses[0], losses[1], rtol=0, atol=0)
    assert len(grads[0]) == len(grads[1]) > 0
    for ga, gb in zip(*grads, strict=True):
        torch.testing.assert_close(ga, gb, rtol=0, atol=0)


@pytest.mark.parametrize("name", NAMES)
def test_overfits_a_fixed_batch(name: str) -> None:
    """Loss on one fixed batch falls >= 10x within a bounded number of CPU steps (flow heads draw
    fresh noise and timesteps every step; progress is measured under one fixed seed)."""
    torch.manual_seed(0)
    head = build_head(name)
    feats, obs, target = make_features(4, seed=5), make_obs(4, seed=6), make_target(4, head.horizon, seed=7)
    opt = torch.optim.AdamW(head.parameters(), lr=3e-3, weight_decay=0.0)

    def eval_loss() -> float:
        state = torch.random.get_rng_state()
        torch.manual_seed(1234)
        with torch.no_grad():
            value = float(head.loss(feats, obs, target).loss)
        torch.random.set_rng_state(state)
        return value

    start, best, steps = eval_loss(), float("inf"), 0
    for steps in range(1, 601):
        opt.zero_grad(set_to_none=True)
        head.loss(feats, obs, target).loss.backward()
        opt.step()
        if steps % 25 == 0:
            best = min(best, eval_loss())
            if best <= start / 10:
                break
    print(f"{name}: loss {start:.4f} -> {best:.4f} in {steps} steps")
    assert best <= start / 10, f"{name}: loss only fell from {start:.4f} to {best:.4f} in {steps} steps"
