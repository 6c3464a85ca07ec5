"""SmolVLM with ``prefix: smolvla`` against lerobot 0.6.1's own SmolVLA prefix computation."""

from __future__ import annotations

import math

import pytest
import torch

from plug_vla.backbones.smolvlm import SmolVLMBackbone
from plug_vla.core.config import bind
from tests.backbones.vlm_util import IMAGE_SIZE, observation, save_tiny_pretrained, schema


@pytest.mark.parametrize("attn", ["sdpa", "eager"])
def test_smolvla_prefix_and_state_token_match_lerobot(tmp_path, attn):
    """Prefix hidden states, per-layer K/V (what the expert reads) and the state token appended by
    ``lm.step`` equal lerobot's SmolVLMWithExpertModel prefill on the same weights."""
    from lerobot.policies.common.vla_utils import make_att_2d_masks
    from lerobot.policies.smolvla.smolvlm_with_expert import SmolVLMWithExpertModel

    model, _ = save_tiny_pretrained("smolvlm", tmp_path)
    ref = SmolVLMWithExpertModel(
        model_id=str(tmp_path),
        load_vlm_weights=False,
        attention_mode="cross_attn",
        self_attn_every_n_layers=2,
        expert_width_multiplier=0.75,
    )
    ref.vlm.load_state_dict(model.state_dict())
    ref.eval()
    s = IMAGE_SIZE["smolvlm"]
    cfg = bind(
        SmolVLMBackbone.Config,
        {"pretrained": str(tmp_path), "image_size": s, "prefix": "smolvla", "attn_implementation": attn},
    )
    bb = SmolVLMBackbone(cfg, schema(s, s)).eval()
    obs = observation(2, s, s, wrist_mask=[True, False])
    g = torch.Generator().manual_seed(1)
    state = torch.randn(2, 1, bb.feature_dim, generator=g)
    with torch.no_grad():
        f = bb.encode(obs, want_layer_kv=True)
        ids, valid, mask, _, pixels = bb.prefix_inputs(obs)
        _, cam_masks = bb.camera_pixels(obs)
        # lerobot's VLAFlowMatching.embed_prefix (add_image_special_tokens=False), step by step
        embs, pads = [], []
        for c in range(pixels.shape[1]):
            e = ref.embed_image(pixels[:, c])
            embs.append(e * torch.tensor(e.shape[-1] ** 0.5, dtype=e.dtype))
            pads.append(cam_masks[:, c, None].expand(-1, e.shape[1]))
        n_img = sum(e.shape[1] for e in embs)
        lang = ref.embed_language_tokens(ids[:, n_img:])
        embs += [lang * math.sqrt(lang.shape[-1]), state]
        pads += [valid[:, n_img:], torch.ones(2, 1, dtype=torch.bool)]
        prefix, pad = torch.cat(embs, 1), torch.cat(pads, 1)
        n = prefix.shape[1] - 1
        att = torch.tensor([0] * n + [1])[None].expand(2, -1)
        (out, _), cache = ref.forward(
            attention_mask=make_att_2d_masks(pad, att),
            position_ids=torch.cumsum(pad, 1) - 1,
            past_key_values=None,
            inputs_embeds=[prefix, None],
            use_cache=True,
        )
        logits, with_state = f.lm.step(state, None)
    assert torch.equal(pad[:, :n], mask)
    assert torch.allclose(f.tokens[mask], out[:, :n][mask], atol=1e-4)
    for layer, (k, v), (k2, v2) in zip(cache.layers, f.layer_kv, with_state.kv, strict=True):
        lk, lv = layer.keys.transpose(1, 2), layer.values.transpose(1, 2)  # (B, N, heads, hd)
        assert torch.allclose(k.transpose(1, 2)[mask], lk[:, :n][mask], atol=1e-4)
        assert torch.allclose(v.transpose(1, 2)[mask], lv[:, :n][mask], atol=1e-4)
        assert torch.allclose(k2[:, :, -1], layer.keys[:, :, -1], atol=1e-4)  # the state token's K/V
        assert torch.allclose(v2[:, :, -1], layer.values[:, :, -1], atol=1e-4)
    assert torch.allclose(logits[:, 0], bb.lm_head(out[:, n]), atol=1e-4)


def test_smolvla_prompt_layout():
    cfg = bind(SmolVLMBackbone.Config, {"preset": "tiny", "prefix": "smolvla", "max_instruction_tokens": 5})
    bb = SmolVLMBackbone(cfg, schema())
    ids = bb.token_ids("pick up the cube")
    t = bb.tokens_per_camera
    assert ids[: 2 * t] == [bb.image_token_id] * (2 * t) and len(ids) == 2 * t + 5
    assert bb.render_prompt("go", expand=False) == "<image><image>go\n"
    assert bb.text_config.rope_parameters["rope_theta"] == 10_000.0
