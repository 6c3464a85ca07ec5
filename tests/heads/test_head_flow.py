"""pi0-style flow head: prefix K/V cached once per prediction, cached == uncached, layer_kv mode,
inpainting for real-time chunking."""

from __future__ import annotations

import pytest
import torch

from plug_vla.core.contracts import ContractError
from plug_vla.heads.base import HeadSpec
from plug_vla.heads.flow import FlowHead
from tests.heads.kit import SPEC, build_head, gen, make_features, make_obs, make_target

MODES = [("tokens", "joint"), ("tokens", "cross_self"), ("layer_kv", "joint"), ("layer_kv", "cross_self")]
B = 2


def flow(attend: str, pattern: str, **kw: object) -> FlowHead:
    head = build_head("flow", attend=attend, pattern=pattern, **kw)
    assert isinstance(head, FlowHead)
    return head.eval()


def uncached_sample(head: FlowHead, feats, obs, noise: torch.Tensor) -> torch.Tensor:  # type: ignore[no-untyped-def]
    """The same Euler loop, recomputing the prefix K/V at every step."""
    x, n = noise.clone(), head.config.num_steps
    with torch.no_grad():
        for i in range(n):
            t = torch.full((noise.shape[0],), 1.0 - i / n)
            x = x - head.velocity(x, t, obs.state, head.prefix_kv(feats), feats.mask) / n
    return x


@pytest.mark.parametrize(("attend", "pattern"), MODES)
def test_cached_equals_uncached(attend: str, pattern: str) -> None:
    head = flow(attend, pattern)
    feats, obs = make_features(B), make_obs(B)
    noise = torch.randn(B, head.horizon, SPEC.action_dim, generator=gen(0))
    cached = head.sample(feats, obs, noise=noise).actions
    torch.testing.assert_close(cached, uncached_sample(head, feats, obs, noise), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(("attend", "pattern"), MODES)
def test_prefix_projection_runs_once_per_prediction(attend: str, pattern: str) -> None:
    head = flow(attend, pattern, num_steps=10)
    calls: list[str] = []
    projections = [(i, layer.prefix_kv) for i, layer in enumerate(head.layers) if layer.prefix_kv is not None]
    expected = head.config.depth if pattern == "joint" else (head.config.depth + 1) // 2
    assert len(projections) == expected
    for i, mod in projections:
        mod.register_forward_hook(lambda m, a, o, i=i: calls.append(str(i)))
    head.sample(make_features(B), make_obs(B), generator=gen(1))
    assert sorted(calls) == sorted(str(i) for i, _ in projections), "one call per layer, not one per step"


def test_layer_kv_mode_reads_backbone_kv() -> None:
    head = flow("layer_kv", "cross_self")
    assert head.wants_layer_kv
    feats = make_features(B)
    for k, v in feats.layer_kv:
        k.requires_grad_(True)
        v.requires_grad_(True)
    head.train()
    head.loss(feats, make_obs(B), make_target(B, head.horizon)).loss.backward()
    # SmolVLA alternation: cross-attention on even layers, self-attention on odd ones; expert layer i
    # reads backbone layer i, so with 2 + 2 layers only backbone layer 0 is read
    assert [layer.kind for layer in head.layers] == ["cross", "self"] and head.source_layer == [0, 1]
    (k0, v0), (k1, _) = feats.layer_kv
    assert k0.grad is not None and k0.grad.abs().sum() > 0 and v0.grad is not None
    assert k1.grad is None


def test_layer_kv_mode_needs_a_backbone_that_exposes_kv() -> None:
    spec = HeadSpec(feature_dim=32, action_dim=4, state_dim=5)
    with pytest.raises(ContractError, match="layer_kv"):
        build_head("flow", spec=spec, attend="layer_kv")
    head = flow("layer_kv", "joint")
    feats = make_features(B)
    with pytest.raises(ContractError, match="want_layer_kv"):
        head.sample(type(feats)(tokens=feats.tokens, mask=feats.mask), make_obs(B))


def test_inpainting_pins_weighted_steps_and_is_a_no_op_at_zero_weight() -> None:
    head = flow("tokens", "joint")
    feats, obs = make_features(B), make_obs(B)
    noise = torch.randn(B, head.horizon, SPEC.action_dim, generator=gen(2))
    prefix = torch.randn(B, head.horizon, SPEC.action_dim, generator=gen(3))
    free = head.sample(feats, obs, noise=noise).actions
    zero = head.sample(
        feats, obs, noise=noise, prefix_actions=prefix, prefix_weights=torch.zeros(head.horizon)
    )
    torch.testing.assert_close(zero.actions, free, rtol=0, atol=1e-6)
    w = torch.zeros(head.horizon)
    w[:3] = 1.0
    pinned = head.sample(feats, obs, noise=noise, prefix_actions=prefix, prefix_weights=w).actions
    torch.testing.assert_close(pinned[:, :3], prefix[:, :3], rtol=0, atol=1e-5)
    assert not torch.allclose(pinned[:, 3:], free[:, 3:])  # the free steps react to the pinned ones


def test_presets_build_the_published_sizes() -> None:
    from plug_vla.core.config import bind

    cfg = bind(FlowHead.Config, {"preset": "g0tiny"})
    assert (cfg.width, cfg.depth, cfg.horizon, cfg.num_steps, cfg.attend) == (720, 16, 32, 10, "layer_kv")
    cfg = bind(FlowHead.Config, {"preset": "g0tiny", "horizon": 16})
    assert cfg.horizon == 16 and cfg.width == 720  # explicit keys win over the preset
