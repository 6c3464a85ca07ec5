"""Contract tests for every registered transformers VLM backbone, on its tiny random-init preset."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from transformers import DynamicCache

from plug_vla.core.config import ConfigError, bind
from plug_vla.core.contracts import ContractError, Features
from plug_vla.core.registry import BACKBONES
from plug_vla.heads.fast import FastLM
from tests.backbones.vlm_util import IMAGE_SIZE, observation, schema, vlm_names

NAMES = vlm_names()


def build(name: str, **over):
    cls = BACKBONES.get(name)
    cfg = bind(cls.Config, {"preset": "tiny", "image_size": IMAGE_SIZE[name], **over}, where="backbone")
    torch.manual_seed(0)
    return cls(cfg, schema()).eval()


def image_token_mask(bb, obs) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N) bool per camera slot: which positions are that camera's image tokens."""
    ids, valid = bb.tokenize(obs.instruction, bb.device)
    is_img = (ids == bb.image_token_id) & valid
    slot = (is_img.long().cumsum(1) - 1) // bb.tokens_per_camera
    return is_img & (slot == 0), is_img & (slot == 1)


def test_all_four_registered():
    assert {"qwen3_vl", "qwen2_5_vl", "smolvlm", "paligemma"} <= set(NAMES)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
@pytest.mark.parametrize("name", NAMES)
def test_features_contract(name, dtype):
    bb = build(name, dtype=dtype, expose_layers=[1, -1])
    obs = observation(2, wrist_mask=[True, False])
    with torch.no_grad():
        f = bb.encode(obs, want_layer_kv=True)
    assert isinstance(f, Features)
    f.check(bb.feature_dim)
    b, n, c = f.tokens.shape
    assert (b, c) == (2, bb.feature_dim)
    assert f.tokens.dtype == (torch.float32 if dtype == "float32" else torch.bfloat16)
    assert f.mask.dtype == torch.bool and tuple(f.mask.shape) == (b, n)
    # masks: the masked wrist camera's image tokens (and only those, besides padding) are False
    front, wrist = image_token_mask(bb, obs)
    assert front.sum(1).tolist() == [bb.tokens_per_camera] * 2
    assert f.mask[front].all()
    assert f.mask[0][wrist[0]].all() and not f.mask[1][wrist[1]].any()
    _, valid = bb.tokenize(obs.instruction, bb.device)
    assert torch.equal(f.mask | wrist, valid)
    # exposed hidden layers
    assert len(f.layers) == 2 and all(tuple(x.shape) == (b, n, c) for x in f.layers)
    assert torch.allclose(f.layers[1].float(), f.tokens.float())  # -1: the final-normed last layer
    # per-layer K/V: every kept LLM layer, (B, kv_heads, N, head_dim)
    assert bb.supports_layer_kv and len(f.layer_kv) == bb.num_layers_exposed() == 2
    for k, v in f.layer_kv:
        assert tuple(k.shape) == tuple(v.shape) == (b, bb.kv_heads, n, bb.head_dim)
        assert k.dtype == f.tokens.dtype
    assert bb.kv_dim == bb.kv_heads * bb.head_dim
    assert f.cache is not None and f.cache.length == n and tuple(f.cache.next_pos.shape) == (b,)
    assert isinstance(f.lm, FastLM) and f.lm.vocab_size == bb.lm_head.out_features
    p = bb.preprocessing
    assert p.image_size == (IMAGE_SIZE[name],) * 2 and p.image_tokens == bb.tokens_per_camera
    assert "{instruction}" in p.prompt_template


@pytest.mark.parametrize("name", NAMES)
def test_no_layer_kv_unless_asked(name):
    bb = build(name)
    with torch.no_grad():
        f = bb.encode(observation(1))
    assert f.layer_kv == () and f.cache is None and f.layers == ()


@pytest.mark.parametrize("name", NAMES)
def test_masked_camera_pixels_do_not_leak(name):
    """A masked camera's pixels influence nothing else: its tokens are out of the attention."""
    bb = build(name)
    obs = observation(2, wrist_mask=[False, False])
    other = replace(obs, images={**obs.images, "wrist": 255 - obs.images["wrist"]})
    with torch.no_grad():
        a, b = bb.encode(obs, want_layer_kv=True), bb.encode(other, want_layer_kv=True)
    m = a.mask
    assert torch.allclose(a.tokens[m], b.tokens[m], atol=1e-5)
    for (ka, va), (kb, vb) in zip(a.layer_kv, b.layer_kv, strict=True):
        assert torch.allclose(ka.transpose(1, 2)[m], kb.transpose(1, 2)[m], atol=1e-5)
        assert torch.allclose(va.transpose(1, 2)[m], vb.transpose(1, 2)[m], atol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_missing_cameras(name):
    bb = build(name)
    obs = observation(2)
    no_wrist = replace(
        obs, images={"front": obs.images["front"]}, image_masks={"front": obs.image_masks["front"]}
    )
    with torch.no_grad():
        f = bb.encode(no_wrist)
    _, wrist = image_token_mask(bb, no_wrist)
    assert not f.mask[wrist].any()  # optional camera missing: slot kept, tokens masked
    no_front = replace(
        obs, images={"wrist": obs.images["wrist"]}, image_masks={"wrist": obs.image_masks["wrist"]}
    )
    with pytest.raises(ContractError, match="front"):
        bb.encode(no_front)
    masked_front = replace(obs, image_masks={**obs.image_masks, "front": torch.tensor([True, False])})
    with pytest.raises(ContractError, match="allow_missing_cameras"):
        bb.encode(masked_front)
    lenient = build(name, allow_missing_cameras=True)
    with torch.no_grad():
        f = lenient.encode(masked_front)
    front, _ = image_token_mask(lenient, masked_front)
    assert f.mask[0][front[0]].all() and not f.mask[1][front[1]].any()


@pytest.mark.parametrize("name", NAMES)
def test_layer_kv_is_what_transformers_caches(name):
    """The recorded K/V equal the keys/values transformers' own DynamicCache stores (post-RoPE)."""
    bb = build(name)
    obs = observation(2, wrist_mask=[True, False])
    ids, _, mask, pos, pixels = bb.prefix_inputs(obs)
    cache = DynamicCache()
    with torch.no_grad():
        f = bb.encode(obs, want_layer_kv=True)
        bb.forward_prefix(ids, mask, pos, pixels, False, cache=cache)
    assert len(cache.layers) == len(f.layer_kv)
    for layer, (k, v) in zip(cache.layers, f.layer_kv, strict=True):
        assert torch.equal(layer.keys, k) and torch.equal(layer.values, v)


@pytest.mark.parametrize("name", NAMES)
def test_eager_attention_records_the_same(name):
    """The K/V recorder wraps whichever attention implementation is configured."""
    obs = observation(2, wrist_mask=[True, False])
    with torch.no_grad():
        a = build(name).encode(obs, want_layer_kv=True)
        b = build(name, attn_implementation="eager").encode(obs, want_layer_kv=True)
    m = a.mask
    assert torch.allclose(a.tokens[m], b.tokens[m], atol=1e-5)
    assert all(torch.allclose(x[0], y[0], atol=1e-5) for x, y in zip(a.layer_kv, b.layer_kv, strict=True))


@pytest.mark.parametrize("name", NAMES)
def test_keep_first_layers(name):
    bb = build(name, layers=1, expose_layers=[0, 1])
    assert bb.num_layers_exposed() == 1 == bb.text_config.num_hidden_layers
    with torch.no_grad():
        f = bb.encode(observation(1), want_layer_kv=True)
    assert len(f.layer_kv) == 1 and len(f.layers) == 2
    with pytest.raises(ConfigError, match="layers"):
        build(name, layers=5)
    with pytest.raises(ConfigError, match="expose_layers"):
        build(name, layers=1, expose_layers=[2])


@pytest.mark.parametrize("name", NAMES)
def test_gradient_checkpointing_keeps_layer_kv_gradients(name):
    """K/V are recorded inside checkpointed layers too, and gradients through them are unchanged."""
    grads = []
    for ckpt in (False, True):
        bb = build(name, gradient_checkpointing=ckpt).train()
        f = bb.encode(observation(2, wrist_mask=[True, False]), want_layer_kv=True)
        loss = (
            sum((k.float() ** 2).mean() + v.float().mean() for k, v in f.layer_kv) + f.tokens[f.mask].mean()
        )
        loss.backward()
        grads.append({n: p.grad.clone() for n, p in bb.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 10
    for n in grads[0]:
        assert torch.allclose(grads[0][n], grads[1][n], atol=1e-5, rtol=1e-4), n


VISION = {
    "qwen3_vl": "vlm.model.visual.",
    "qwen2_5_vl": "vlm.model.visual.",
    "smolvlm": "vlm.model.vision_model.",
    "paligemma": "vlm.model.vision_tower.",
}


@pytest.mark.parametrize("name", NAMES)
def test_freeze_and_lora(name):
    vision = VISION[name]
    bb = build(name, freeze=[vision + "*"])
    for n, p in bb.named_parameters():
        assert p.requires_grad == (not n.startswith(vision)), n
    lora = build(name, lora={"r": 4, "alpha": 8, "target_modules": ["q_proj", "v_proj"]})
    lm_params = dict(lora.language_model.named_parameters())
    assert any("lora_" in n for n in lm_params)
    assert all(p.requires_grad == ("lora_" in n) for n, p in lm_params.items())
    assert all(p.requires_grad for n, p in lora.named_parameters() if n.startswith(vision))
    lora.train()
    f = lora.encode(observation(1), want_layer_kv=True)
    (f.tokens.sum() + f.layer_kv[0][1].sum()).backward()
    assert all(p.grad is not None for n, p in lm_params.items() if "lora_B" in n)
    with pytest.raises(ConfigError, match="matches no parameter"):
        build(name, freeze=["nothing.like.this*"])


@pytest.mark.parametrize("name", NAMES)
def test_lm_step_continues_the_prefix(name):
    """FAST's LM path: step(suffix, None) gives the logits of one pass over prefix + suffix, and
    token-by-token steps give the same as one step; the prefix cache is left untouched."""
    bb = build(name)
    obs = observation(1)
    suffix = torch.tensor([[3, 7, 11]])
    ids, valid, mask, pos, pixels = bb.prefix_inputs(obs)
    n = ids.shape[1]
    full = torch.cat([ids, suffix], 1)
    fvalid = torch.ones_like(full, dtype=torch.bool)
    with torch.no_grad():
        f = bb.encode(obs, want_layer_kv=True)
        before = [k.clone() for k, _ in f.cache.kv]
        logits, cache = f.lm.step(f.lm.embed(suffix), None)
        if name == "paligemma":  # prefix-LM: bidirectional prefix, causal suffix
            out = bb.vlm.model(
                input_ids=full,
                pixel_values=pixels.flatten(0, 1),
                attention_mask=fvalid,
                position_ids=bb.position_ids(full, fvalid, fvalid),
                token_type_ids=torch.cat([torch.zeros_like(ids), torch.ones_like(suffix)], 1),
            )
        else:
            out = bb.forward_prefix(full, fvalid, bb.position_ids(full, fvalid, fvalid), pixels, False)
        ref = bb.lm_head(out.last_hidden_state[:, n:])
        assert torch.allclose(logits, ref, atol=1e-4), (logits - ref).abs().max()
        c = None
        pieces = []
        for i in range(suffix.shape[1]):
            lg, c = f.lm.step(f.lm.embed(suffix[:, i : i + 1]), c)
            pieces.append(lg)
        assert torch.allclose(torch.cat(pieces, 1), logits, atol=1e-4)
    assert cache.length == n + 3 and torch.equal(cache.next_pos, f.cache.next_pos + 3)
    assert all(torch.equal(a, k) for a, (k, _) in zip(before, f.cache.kv, strict=True))


@pytest.mark.parametrize("name", NAMES)
def test_lm_step_without_recorded_prefix(name):
    bb = build(name)
    obs = observation(2, wrist_mask=[True, False])
    suffix = torch.tensor([[3, 7], [5, 9]])
    with torch.no_grad():
        ref, _ = bb.encode(obs, want_layer_kv=True).lm.step(
            bb.language_model.get_input_embeddings()(suffix), None
        )
        f = bb.encode(obs)
        with pytest.warns(UserWarning, match="second time"):
            type(f.lm)._warned = False
            logits, _ = f.lm.step(f.lm.embed(suffix), None)
    assert torch.allclose(logits, ref, atol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_unknown_preset_and_missing_source(name):
    cls = BACKBONES.get(name)
    with pytest.raises(ConfigError, match="tiny"):
        cls(bind(cls.Config, {"preset": "tiyn"}), schema())
    with pytest.raises(ConfigError, match="pretrained"):
        cls(bind(cls.Config, {}), schema())
    with pytest.raises(ConfigError, match="config.json"):
        cls(bind(cls.Config, {"pretrained": "/nonexistent/folder"}), schema())
