"""GR00T-style DiT head: cached cross-attention K/V, per-embodiment weight banks, mid-layer features,
padded action dims."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from plug_vla.core.contracts import ContractError
from plug_vla.heads.gr00t import Gr00tHead
from tests.heads.kit import SPEC, build_head, gen, make_features, make_obs, make_target

B = 3


def gr00t(**kw: object) -> Gr00tHead:
    head = build_head("gr00t", **kw)
    assert isinstance(head, Gr00tHead)
    return head.eval()


def test_defaults_follow_gr00t() -> None:
    head = gr00t()
    assert head.config.num_steps == 4
    assert [blk.cross for blk in head.blocks] == [True, False]  # even: cross-attention, odd: self


def test_cached_equals_uncached() -> None:
    head = gr00t()
    feats, obs = make_features(B), make_obs(B)
    noise = torch.randn(B, head.horizon, SPEC.action_dim, generator=gen(0))
    cached = head.sample(feats, obs, noise=noise).actions
    cat = head.embodiment(obs)
    x, n = noise.clone(), head.config.num_steps
    with torch.no_grad():
        for i in range(n):
            t = torch.full((B,), i / n)
            x = (
                x
                + head.velocity(x, t, head.state_token(obs, cat), head.context_kv(feats), feats.mask, cat) / n
            )
    torch.testing.assert_close(cached, x, rtol=1e-5, atol=1e-5)


def test_cross_attention_kv_projected_once_per_prediction() -> None:
    head = gr00t(depth=4, num_steps=4)
    calls: list[int] = []
    for i, blk in enumerate(head.blocks):
        if blk.cross:
            blk.kv.register_forward_hook(lambda m, a, o, i=i: calls.append(i))
    head.sample(make_features(B), make_obs(B), generator=gen(1))
    assert sorted(calls) == [0, 2]


def test_embodiment_slots_are_gathered_per_sample() -> None:
    head = gr00t()
    feats, obs = make_features(B), make_obs(B)
    noise = torch.randn(B, head.horizon, SPEC.action_dim, generator=gen(2))
    batched = head.sample(feats, obs, noise=noise).actions
    for i in range(B):  # each item alone gives what it got inside the mixed batch
        fi = replace(
            feats, tokens=feats.tokens[i : i + 1], mask=feats.mask[i : i + 1], layers=(), layer_kv=()
        )
        oi = replace(
            obs,
            state=obs.state[i : i + 1],
            embodiment_id=obs.embodiment_id[i : i + 1],
            instruction=("x",),
            images={},
            image_masks={},
        )
        torch.testing.assert_close(
            head.sample(fi, oi, noise=noise[i : i + 1]).actions, batched[i : i + 1], rtol=1e-5, atol=1e-5
        )
    other = replace(obs, embodiment_id=(obs.embodiment_id + 1) % SPEC.num_embodiments)
    assert not torch.allclose(head.sample(feats, other, noise=noise).actions, batched)
    with pytest.raises(ContractError, match="embodiment"):
        head.sample(feats, replace(obs, embodiment_id=torch.full((B,), 99)), noise=noise)


def test_feature_layer_reads_a_layernormed_middle_layer() -> None:
    head = gr00t(feature_layer=0).train()
    feats = make_features(B, requires_grad=True)
    feats.layers[0].requires_grad_(True)
    head.loss(feats, make_obs(B), make_target(B, head.horizon)).loss.backward()
    assert feats.layers[0].grad is not None and feats.layers[0].grad.abs().sum() > 0
    assert feats.tokens.grad is None  # the last layer is not read
    with pytest.raises(ContractError, match="feature_layer"):
        gr00t(feature_layer=5).sample(feats, make_obs(B))


def test_padded_action_dims_do_not_count() -> None:
    """Padded dims (dim_mask False) are masked out of the loss: their predictions get no gradient."""
    head = gr00t().train()
    feats, obs, target = make_features(B), make_obs(B), make_target(B, head.horizon)
    dim_mask = torch.ones(B, SPEC.action_dim, dtype=torch.bool)
    dim_mask[:, -1] = False
    head.loss(feats, obs, replace(target, dim_mask=dim_mask)).loss.backward()
    out_bias = head.action_decoder.fc2.bias.grad  # (num_embodiments, D): one row per embodiment slot
    assert out_bias is not None
    assert (out_bias[:, -1] == 0).all() and out_bias[:, :-1].abs().sum() > 0


def test_inpainting_pins_weighted_steps() -> None:
    head = gr00t()
    feats, obs = make_features(B), make_obs(B)
    prefix = torch.randn(B, head.horizon, SPEC.action_dim, generator=gen(4))
    w = torch.zeros(head.horizon)
    w[:2] = 1.0
    out = head.sample(feats, obs, generator=gen(5), prefix_actions=prefix, prefix_weights=w).actions
    torch.testing.assert_close(out[:, :2], prefix[:, :2], rtol=0, atol=1e-5)
