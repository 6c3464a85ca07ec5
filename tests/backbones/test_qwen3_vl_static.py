"""Qwen3-VL's static-shape inference path (issue #9): the same numbers as transformers' forward,
and nothing in the vision tower or the LLM prefix that a CUDA graph cannot capture."""

from __future__ import annotations

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from plug_vla.backbones.qwen3_vl import Qwen3VLBackbone, vision_block
from plug_vla.core.config import bind
from plug_vla.core.contracts import CameraSpec, Observation, Schema

SCHEMA = Schema(
    cameras=(
        CameraSpec("front", "observation.images.front", (3, 24, 20)),
        CameraSpec("wrist", "observation.images.wrist", (3, 24, 20)),
    ),
    state_dim=4,
    action_dim=3,
)


def observation(b: int, seed: int = 0) -> Observation:
    g = torch.Generator().manual_seed(seed)
    imgs = {
        k: torch.randint(0, 256, (b, 3, 24, 20), dtype=torch.uint8, generator=g) for k in ("front", "wrist")
    }
    return Observation(
        images=imgs,
        image_masks={k: torch.ones(b, dtype=torch.bool) for k in imgs},
        state=torch.zeros(b, 4),
        instruction=("pick up the red cube", "open the drawer")[:b],
    )


@pytest.fixture(scope="module")
def backbone() -> Qwen3VLBackbone:
    torch.manual_seed(0)
    # 16 x 16 px images: 4 x 4 patches of 4 px per image, so per-image attention has 16 patches
    cfg = bind(Qwen3VLBackbone.Config, {"preset": "tiny", "image_size": 16}, where="backbone")
    return Qwen3VLBackbone(cfg, SCHEMA).eval()


def test_batched_vision_block_matches_transformers_per_image_attention(backbone: Qwen3VLBackbone) -> None:
    vis = backbone.vlm.model.visual
    n, per = 3, 16
    grid = torch.tensor([[1, 4, 4]] * n)
    x = torch.randn(n * per, vis.config.hidden_size)
    rot = vis.rot_pos_emb(grid)
    emb = torch.cat((rot, rot), -1)
    rope = (emb.cos(), emb.sin())
    cu = torch.tensor([0, per, 2 * per, 3 * per], dtype=torch.int32)
    with torch.no_grad():
        ref = vis.blocks[0](x, cu_seqlens=cu, position_embeddings=rope)
        ours = vision_block(vis.blocks[0], x, rope, n)
        # attention over all images at once would differ: the per-image split is what is matched
        joint = vis.blocks[0](
            x, cu_seqlens=torch.tensor([0, n * per], dtype=torch.int32), position_embeddings=rope
        )
    torch.testing.assert_close(ours, ref, atol=1e-5, rtol=1e-5)
    assert (joint - ref).abs().max() > 1e-3


@pytest.mark.parametrize("b", [1, 2])
@pytest.mark.parametrize("want_kv", [False, True])
def test_encode_static_matches_encode(backbone: Qwen3VLBackbone, b: int, want_kv: bool) -> None:
    obs = observation(b)
    assert backbone.static_prefix is False
    with torch.no_grad():
        ref = backbone.encode(obs, want_layer_kv=want_kv)
        assert backbone.static_applies()
        ours = backbone.encode_static(obs, want_layer_kv=want_kv)
        again = backbone.encode_static(observation(b, seed=1), want_layer_kv=want_kv)  # cached inputs reused
        other = backbone.encode(observation(b, seed=1), want_layer_kv=want_kv)
    assert torch.equal(ours.mask, ref.mask)
    torch.testing.assert_close(ours.tokens, ref.tokens, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(again.tokens, other.tokens, atol=1e-5, rtol=1e-5)
    assert (again.tokens - ours.tokens).abs().max() > 1e-4  # the pixels do reach the prefix
    if want_kv:
        assert ref.cache is not None and ours.cache is not None
        assert torch.equal(ours.cache.next_pos, ref.cache.next_pos)
        for (k, v), (rk, rv) in zip(ours.layer_kv, ref.layer_kv, strict=True):
            torch.testing.assert_close(k, rk, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(v, rv, atol=1e-5, rtol=1e-5)


def test_static_prefix_switch_and_when_it_applies(backbone: Qwen3VLBackbone) -> None:
    obs = observation(1)
    with torch.no_grad():
        ref = backbone.encode(obs)
        backbone.static_prefix = True
        try:
            ours = backbone.encode(obs)
        finally:
            backbone.static_prefix = False
    torch.testing.assert_close(ours.tokens, ref.tokens, atol=1e-5, rtol=1e-5)
    assert not backbone.static_applies()  # grad enabled: training takes transformers' path
    cfg = bind(Qwen3VLBackbone.Config, {"preset": "tiny", "image_size": 16}, where="backbone")
    optional = Schema(
        cameras=(
            SCHEMA.cameras[0],
            CameraSpec("wrist", "observation.images.wrist", (3, 24, 20), optional=True),
        ),
        state_dim=4,
        action_dim=3,
    )
    with torch.no_grad():
        assert not Qwen3VLBackbone(cfg, optional).static_applies()  # a maskable camera changes the mask


def test_vision_and_lm_static_make_no_host_copies_or_syncs(backbone: Qwen3VLBackbone) -> None:
    """CUDA graphs refuse host->device copies and host syncs during capture: the two functions the
    bench captures must create no tensor from Python data (``lift_fresh``), read none back
    (``_local_scalar_dense``, ``item``) and index by no boolean mask (``nonzero``). Checked on the CPU
    by the ops dispatched."""
    obs = observation(1)
    with torch.no_grad():
        sp = backbone.static_inputs(tuple(obs.instruction))
        pixels, _ = backbone.camera_pixels(obs)
        from plug_vla.backbones.qwen_vl_common import patch_rows

        patches = patch_rows(pixels.flatten(0, 1), backbone.patch_size, backbone.merge_size, 2)
        ops: list[str] = []

        class Record(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
                ops.append(str(func))
                return func(*args, **(kwargs or {}))

        with Record():
            emb, deep = backbone.vision_static(patches, sp.vision_pos, *sp.vision_rope, 2)
            out = backbone.lm_static(sp.ids, sp.image_index, emb, deep, *sp.rope, sp.attn_mask)
    assert out.shape == (1, sp.ids.shape[1], backbone.feature_dim)
    assert len(ops) > 100  # the prefix really ran under the recorder
    bad = sorted(
        {op for op in ops if any(s in op for s in ("lift_fresh", "_local_scalar_dense", "item", "nonzero"))}
    )
    assert bad == [], bad
