"""The VLM backbones with the real token and flow heads: FAST through ``Features.lm``, flow via layer K/V."""

from __future__ import annotations

import warnings

import pytest
import torch

from plug_vla.core.config import bind
from plug_vla.core.contracts import ActionTarget
from plug_vla.core.registry import BACKBONES, HEADS
from plug_vla.heads.base import HeadSpec
from tests.backbones.vlm_util import IMAGE_SIZE, observation, schema, vlm_names

NAMES = vlm_names()


def backbone(name: str, **over):
    cls = BACKBONES.get(name)
    torch.manual_seed(0)
    return cls(bind(cls.Config, {"preset": "tiny", "image_size": IMAGE_SIZE[name], **over}), schema())


def spec(bb) -> HeadSpec:
    return HeadSpec(
        feature_dim=bb.feature_dim,
        action_dim=3,
        state_dim=4,
        backbone_has_lm=bb.has_language_model,
        backbone_layers=bb.num_layers_exposed(),
        backbone_kv_dim=bb.kv_dim,
    )


def target() -> ActionTarget:
    g = torch.Generator().manual_seed(0)
    return ActionTarget(
        actions=torch.rand(2, 8, 3, generator=g) * 2 - 1, is_pad=torch.zeros(2, 8, dtype=torch.bool)
    )


@pytest.mark.parametrize("name", NAMES)
def test_fast_head_decodes_with_the_backbone_lm(name):
    # a vocabulary large enough for the tiny FAST tokenizer's 322 ids past 128 reserved ones
    bb = backbone(name, config={"text_config": {"vocab_size": 1024}}, lm_reserved_tail=128)
    cls = HEADS.get("fast")
    head = cls(bind(cls.Config, {"preset": "tiny"}), spec(bb))
    assert head.wants_layer_kv
    head.fit(
        target().actions.repeat(16, 1, 1)
        + 0.01 * torch.randn(32, 8, 3, generator=torch.Generator().manual_seed(1))
    )
    obs = observation(2, wrist_mask=[True, False])
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # no second prefix pass
        loss = head.loss(bb.encode(obs, want_layer_kv=True), obs, target()).loss
        loss.backward()
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in bb.language_model.parameters())
        with torch.no_grad():
            chunk = head.sample(bb.eval().encode(obs, want_layer_kv=True), obs)
    assert torch.isfinite(loss) and tuple(chunk.actions.shape) == (2, 8, 3)


@pytest.mark.parametrize("name", NAMES)
def test_flow_head_attends_layer_kv(name):
    bb = backbone(name)
    cls = HEADS.get("flow")
    head = cls(bind(cls.Config, {"preset": "tiny", "attend": "layer_kv"}), spec(bb))
    obs = observation(2, wrist_mask=[True, False])
    loss = head.loss(bb.encode(obs, want_layer_kv=head.wants_layer_kv), obs, target()).loss
    loss.backward()
    assert any(p.grad is not None for p in bb.language_model.parameters())
    with torch.no_grad():
        chunk = head.sample(bb.eval().encode(obs, want_layer_kv=True), obs)
    assert tuple(chunk.actions.shape) == (2, 8, 3)
