"""OFTHead specifics (the generic head contract runs in test_contracts_heads.py)."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

from plug_vla.backbones.timm import TimmBackbone, TimmBackboneConfig
from plug_vla.core.config import bind
from plug_vla.core.contracts import ActionChunk, ActionTarget, CameraSpec, Features, Observation, Schema
from plug_vla.heads.base import HeadSpec
from plug_vla.heads.oft import OFTHead, OFTHeadConfig
from tests.heads.kit import SPEC, make_features, make_obs, make_target

QUERIES = ("step", "step_dim")


def build(seed: int = 0, spec: HeadSpec = SPEC, **overrides: object) -> OFTHead:
    torch.manual_seed(seed)
    return OFTHead(bind(OFTHeadConfig, {"preset": "tiny", **overrides}, where="head"), spec)


def overfit(
    params: list[torch.nn.Parameter], loss_fn: Callable[[], torch.Tensor], max_steps: int, lr: float = 3e-3
) -> tuple[float, float, int]:
    """AdamW on a fixed batch until the loss is 10x lower (checked every 10 steps)."""
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    with torch.no_grad():
        start = float(loss_fn())
    best, step = start, 0
    for step in range(1, max_steps + 1):
        opt.zero_grad(set_to_none=True)
        loss_fn().backward()
        opt.step()
        if step % 10 == 0:
            with torch.no_grad():
                best = min(best, float(loss_fn()))
            if best <= start / 10:
                break
    return start, best, step


def test_presets_and_config() -> None:
    cfg = bind(OFTHeadConfig, {"preset": "tiny", "horizon": 5})
    assert (cfg.hidden, cfg.n_layers, cfg.horizon, cfg.mlp_resnet_blocks) == (32, 1, 5, 2)
    assert OFTHeadConfig().horizon == 8 and OFTHeadConfig().use_state_token
    with pytest.raises(ValueError, match="divisible"):
        OFTHead(OFTHeadConfig(hidden=30, n_heads=4), SPEC)


@pytest.mark.parametrize("queries", QUERIES)
def test_shapes_loss_and_gradients(queries: str) -> None:
    head = build(queries=queries)
    assert head.queries.shape[0] == head.horizon * (SPEC.action_dim if queries == "step_dim" else 1)
    feats = make_features(3, requires_grad=True)
    out = head.loss(feats, make_obs(3), make_target(3, head.horizon))
    assert out.loss.ndim == 0 and torch.isfinite(out.loss) and set(out.metrics) == {"l1", "mse"}
    out.loss.backward()
    assert feats.tokens.grad is not None and feats.tokens.grad.abs().sum() > 0
    assert all(p.grad is not None for p in head.parameters() if p is not head.embodiment_embed.weight)
    chunk = head.eval().sample(make_features(3), make_obs(3))
    assert isinstance(chunk, ActionChunk) and chunk.normalized
    assert tuple(chunk.actions.shape) == (3, head.horizon, SPEC.action_dim)
    assert torch.isfinite(chunk.actions).all()


def test_loss_is_l1_over_real_steps_and_dims_only() -> None:
    head = build().eval()
    feats, obs, target = make_features(3), make_obs(3), make_target(3, head.horizon)
    pred = head.sample(feats, obs).actions
    w = (~target.is_pad).unsqueeze(-1) & target.dim_mask.unsqueeze(1)
    want = ((pred - target.actions).abs() * w).sum() / w.sum()
    torch.testing.assert_close(head.loss(feats, obs, target).loss, want)
    # changing padded steps / padded dims of the target leaves the loss unchanged
    junk = target.actions.clone()
    junk[~w] = 100.0
    junk_target = ActionTarget(junk, target.is_pad, target.dim_mask)
    torch.testing.assert_close(head.loss(feats, obs, junk_target).loss, want)


def test_padded_tokens_are_ignored_and_state_matters() -> None:
    head = build().eval()
    feats, obs = make_features(3), make_obs(3)
    base = head.sample(feats, obs).actions
    tokens = feats.tokens.clone()
    tokens[~feats.mask] = 50.0  # item 1's last token is padding
    moved = head.sample(Features(tokens=tokens, mask=feats.mask), obs).actions
    torch.testing.assert_close(moved, base)
    other_state = Observation(
        obs.images, obs.image_masks, obs.state + 1.0, obs.instruction, obs.embodiment_id
    )
    assert (head.sample(feats, other_state).actions - base).abs().max() > 1e-4
    no_state = build(use_state_token=False).eval()
    torch.testing.assert_close(
        no_state.sample(feats, other_state).actions, no_state.sample(feats, obs).actions
    )


def test_one_parallel_pass_per_chunk() -> None:
    """All H actions come from one decoder call (no autoregressive / iterative loop)."""
    head = build().eval()
    calls = []
    head.decoder.register_forward_hook(lambda *_: calls.append(1))
    head.sample(make_features(2), make_obs(2))
    assert len(calls) == 1


def test_seeded_reproducibility() -> None:
    a, b = build(seed=5, dropout=0.1), build(seed=5, dropout=0.1)
    for (na, pa), (nb, pb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert na == nb and torch.equal(pa, pb), na
    feats, obs, target = make_features(3), make_obs(3), make_target(3, a.horizon)
    torch.manual_seed(9)
    la = a.train().loss(feats, obs, target).loss
    torch.manual_seed(9)
    lb = b.train().loss(feats, obs, target).loss
    torch.testing.assert_close(la, lb, rtol=0, atol=0)
    sa = a.eval().sample(feats, obs).actions
    torch.testing.assert_close(sa, a.sample(feats, obs).actions, rtol=0, atol=0)
    assert (build(seed=6).eval().sample(feats, obs).actions - sa).abs().max() > 1e-5


@pytest.mark.parametrize("queries", QUERIES)
def test_overfits_a_fixed_batch(queries: str) -> None:
    head = build(seed=0, queries=queries)
    feats, obs, target = make_features(8, seed=5), make_obs(8, seed=6), make_target(8, head.horizon, seed=7)
    start, best, steps = overfit(list(head.parameters()), lambda: head.loss(feats, obs, target).loss, 400)
    print(f"oft[{queries}]: L1 {start:.4f} -> {best:.4f} in {steps} steps")
    assert best <= start / 10, f"L1 only fell from {start:.4f} to {best:.4f} in {steps} steps"


def test_end_to_end_with_timm_backbone_uses_the_instruction() -> None:
    """Same images and state, different instruction, different target chunk: the tiny TimmBackbone +
    OFTHead pair must fit both, which it can only do through the language path (FiLM + text tokens)."""
    schema = Schema(
        (CameraSpec("front", "front", (3, 32, 32)), CameraSpec("wrist", "wrist", (3, 32, 32))), 10, 4
    )
    torch.manual_seed(0)
    bb = TimmBackbone(bind(TimmBackboneConfig, {"preset": "tiny"}), schema)
    tasks = ("pick up the red cube", "pick up the blue cube")
    bb.fit_text(tasks)
    head = OFTHead(bind(OFTHeadConfig, {"preset": "tiny"}), HeadSpec(bb.feature_dim, 4, 10))
    g = torch.Generator().manual_seed(1)
    img = {
        c: torch.randint(0, 256, (1, 3, 32, 32), generator=g, dtype=torch.uint8).repeat(4, 1, 1, 1)
        for c in ("front", "wrist")
    }
    obs = Observation(
        images=img,
        image_masks={c: torch.ones(4, dtype=torch.bool) for c in img},
        state=torch.randn(1, 10, generator=g).repeat(4, 1),
        instruction=tasks * 2,
    )
    chunk = torch.linspace(-1, 1, 8).view(1, 8, 1).repeat(1, 1, 4)
    target = ActionTarget(torch.cat([chunk, -chunk]).repeat(2, 1, 1), torch.zeros(4, 8, dtype=torch.bool))

    def loss() -> torch.Tensor:
        return head.loss(bb.encode(obs), obs, target).loss

    bb.train()
    start, best, steps = overfit([*bb.parameters(), *head.parameters()], loss, 300)
    print(f"timm+oft: L1 {start:.4f} -> {best:.4f} in {steps} steps")
    assert best <= start / 10
    bb.eval()
    head.eval()
    pred = head.sample(bb.encode(obs), obs).actions
    assert (pred[0] - pred[1]).abs().mean() > 1.0, "the two instructions give the same actions"
