"""Full-size presets (meta-device parameter counts vs the published checkpoints) and Qwen helpers."""

from __future__ import annotations

import importlib

import pytest
import torch

from plug_vla.backbones.qwen_vl_common import mrope_positions, patchify
from plug_vla.core.registry import BACKBONES
from tests.backbones.vlm_util import tiny_hf_model, vlm_names

NAMES = vlm_names()


@pytest.mark.parametrize("name", NAMES)
def test_full_size_presets_match_published_parameter_counts(name):
    cls = BACKBONES.get(name)
    module = importlib.import_module(cls.__module__)
    counts = module.preset_param_counts()
    assert counts and set(counts) == set(cls.PUBLISHED) and set(counts) <= set(cls.PRESETS)
    for preset, (built, published, source) in counts.items():
        assert source and abs(built - published) <= 0.01 * published, (preset, built, published)


def test_exact_counts_of_the_anchor_models():
    """Where the published safetensors total is known exactly, the meta build reproduces it."""
    from plug_vla.backbones import qwen2_5_vl, qwen3_vl, smolvlm

    assert qwen3_vl.preset_param_counts()["qwen3-vl-8b-instruct"][0] == 8_767_123_696
    assert smolvlm.preset_param_counts()["smolvlm2-500m-video-instruct"][0] == 507_482_304
    assert qwen2_5_vl.preset_param_counts()["qwen2.5-vl-3b-instruct"][0] == 3_754_622_976


@pytest.mark.parametrize("name", ["qwen2_5_vl", "qwen3_vl"])
def test_mrope_positions_match_get_rope_index(name):
    model = tiny_hf_model(name)
    cfg = model.config
    img, vs, ve = cfg.image_token_id, cfg.vision_start_token_id, cfg.vision_end_token_id
    block = [vs] + [img] * 6 + [ve]  # a 2 x 3 token grid
    rows = [[1, 2] + block + block + [3, 4, 5], [1] + block + [6] + block + [7]]
    n = max(map(len, rows))
    ids = torch.tensor([r + [0] * (n - len(r)) for r in rows])
    valid = torch.tensor([[True] * len(r) + [False] * (n - len(r)) for r in rows])
    grid = torch.tensor([[1, 4, 6]] * 4)  # 4 x 6 patches merged 2 x 2 -> 2 x 3 tokens
    ref, _ = model.model.get_rope_index(
        ids, mm_token_type_ids=(ids == img).int(), image_grid_thw=grid, attention_mask=valid.long()
    )
    assert torch.equal(mrope_positions(ids, valid, img, (2, 3)), ref)


def test_patchify_matches_the_qwen_image_processor():
    from transformers import Qwen2VLImageProcessor

    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (2, 3, 16, 24), dtype=torch.uint8, generator=g)
    proc = Qwen2VLImageProcessor(
        patch_size=4, merge_size=2, temporal_patch_size=2, size={"shortest_edge": 64, "longest_edge": 1 << 16}
    )
    ref = proc(images=list(images), return_tensors="pt")
    mean = torch.tensor(proc.image_mean).view(1, 3, 1, 1)
    std = torch.tensor(proc.image_std).view(1, 3, 1, 1)
    flat, grid = patchify((images.float() / 255 - mean) / std, 4, 2, 2)
    assert torch.equal(grid, ref["image_grid_thw"])
    assert torch.allclose(flat, ref["pixel_values"], atol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_standin_tokenizer_uses_the_config_ids(name):
    cls = BACKBONES.get(name)
    model = tiny_hf_model(name)
    tok = cls.make_standin_tokenizer(model.config)
    image_tok = "<|image_pad|>" if name.startswith("qwen") else "<image>"
    assert tok.convert_tokens_to_ids(image_tok) == model.config.image_token_id
    text = "pick up the cube, ok?"
    ids = tok(image_tok + text, add_special_tokens=False)["input_ids"]
    assert ids[0] == model.config.image_token_id and tok.decode(ids[1:]) == text
    assert max(tok.get_vocab().values()) < model.config.get_text_config().vocab_size


@pytest.mark.parametrize("name", NAMES)
def test_show_backbone_prints_full_size_counts(name, capsys):
    """``plug-vla show backbone <name>``: every published preset with its meta-device count, the
    published count and its source, within 1%."""
    from plug_vla.cli import main

    assert main(["show", "backbone", name]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("preset") and "published" in line)
    rows = {line.split()[0]: line.split() for line in lines[header + 1 :] if line.strip()}
    cls = BACKBONES.get(name)
    assert set(rows) == set(cls.PUBLISHED) and rows
    for preset, cols in rows.items():
        built, published = int(cols[1].replace(",", "")), int(cols[2].replace(",", ""))
        assert published == cls.PUBLISHED[preset][0]
        assert abs(built - published) <= 0.01 * published, (preset, built, published)
        assert abs(float(cols[3].rstrip("%"))) <= 1.0
        assert " ".join(cols[4:]) == " ".join(cls.PUBLISHED[preset][1].split()) != ""  # the cited source
