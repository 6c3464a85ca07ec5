"""Loading hub-layout folders: identical to transformers' own processor + model; assets round trip."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from plug_vla.core.config import bind
from plug_vla.core.registry import BACKBONES
from tests.backbones.vlm_util import (
    IMAGE_SIZE,
    observation,
    reference_inputs,
    save_tiny_pretrained,
    schema,
    vlm_names,
)

NAMES = vlm_names()


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    """One tiny hub-layout folder per backbone: name -> (folder, transformers model, processor)."""
    out = {}
    for name in NAMES:
        folder = tmp_path_factory.mktemp(f"hub_{name}")
        model, processor = save_tiny_pretrained(name, folder)
        out[name] = (folder, model, processor)
    return out


def load(name, folder, **over):
    cls = BACKBONES.get(name)
    s = IMAGE_SIZE[name]
    cfg = bind(cls.Config, {"pretrained": str(folder), "image_size": s, **over}, where="backbone")
    return cls(cfg, schema(s, s)).eval()


@pytest.mark.parametrize("name", NAMES)
def test_pretrained_matches_transformers(name, pretrained):
    """Same token ids as the model's processor, same hidden states as the transformers model."""
    folder, model, processor = pretrained[name]
    bb = load(name, folder)
    s = IMAGE_SIZE[name]
    obs = observation(2, s, s)  # cameras already at the model's size: no resampling to compare
    ref_in = reference_inputs(name, processor, obs, bb.schema.camera_names)
    ids, valid = bb.tokenize(obs.instruction, bb.device)
    assert torch.equal(ids[valid], ref_in["input_ids"][ref_in["attention_mask"].bool()])
    assert torch.equal(valid, ref_in["attention_mask"].bool())
    with torch.no_grad():
        f = bb.encode(obs, want_layer_kv=True)
        ref = model.model(**ref_in)
    assert torch.allclose(f.tokens[valid], ref.last_hidden_state[valid], atol=1e-4)
    # the weights are the folder's, not a fresh init
    for (n, p), q in zip(bb.vlm.named_parameters(), model.parameters(), strict=True):
        assert torch.equal(p, q), n


@pytest.mark.parametrize("name", NAMES)
def test_pretrained_layers_and_dtype(name, pretrained):
    folder, model, _ = pretrained[name]
    bb = load(name, folder, layers=1, dtype="bfloat16")
    assert bb.num_layers_exposed() == 1 and bb.dtype == torch.bfloat16
    ref = model.model.language_model if hasattr(model.model, "language_model") else model.model.text_model
    assert torch.equal(
        bb.language_model.layers[0].mlp.down_proj.weight.float(),
        ref.layers[0].mlp.down_proj.weight.bfloat16().float(),
    )


@pytest.mark.parametrize(
    "name,over",
    [(n, {}) for n in NAMES] + [(n, {"layers": 1, "lora": {"r": 2}, "expose_layers": [1]}) for n in NAMES],
)
def test_save_assets_rebuilds_without_the_pretrained_folder(name, over, pretrained, tmp_path):
    folder, _, _ = pretrained[name]
    copy = tmp_path / "hub"
    shutil.copytree(folder, copy)
    bb = load(name, copy, **over)
    assets = tmp_path / "assets"
    bb.save_assets(assets)
    assert (assets / "config.json").is_file() and (assets / "tokenizer.json").is_file()
    assert json.loads((assets / "config.json").read_text())["model_type"] == bb.vlm.config.model_type
    shutil.rmtree(copy)  # the policy directory must not need it
    cls = BACKBONES.get(name)
    s = IMAGE_SIZE[name]
    cfg = bind(cls.Config, {"pretrained": str(copy), "image_size": s, **over}, where="backbone")
    torch.manual_seed(123)  # a different random init: the weights must come from the state dict
    rebuilt = cls(cfg, schema(s, s), assets=assets).eval()
    missing, unexpected = rebuilt.load_state_dict(bb.state_dict(), strict=True)
    assert not missing and not unexpected
    obs = observation(2, s, s, wrist_mask=[True, False])
    with torch.no_grad():
        a, b = bb.encode(obs, want_layer_kv=True), rebuilt.encode(obs, want_layer_kv=True)
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.mask, b.mask)
    assert all(torch.equal(x[0], y[0]) for x, y in zip(a.layer_kv, b.layer_kv, strict=True))
    assert rebuilt.preprocessing == bb.preprocessing


@pytest.mark.parametrize("name", NAMES)
def test_random_init_assets_round_trip(name, tmp_path):
    """A preset (stand-in tokenizer, fallback chat template) saves and rebuilds the same way."""
    cls = BACKBONES.get(name)
    cfg = bind(cls.Config, {"preset": "tiny", "image_size": IMAGE_SIZE[name]}, where="backbone")
    bb = cls(cfg, schema()).eval()
    bb.save_assets(tmp_path)
    rebuilt = cls(cfg, schema(), assets=tmp_path).eval()
    rebuilt.load_state_dict(bb.state_dict())
    obs = observation(2)
    assert rebuilt.render_prompt("x") == bb.render_prompt("x")
    with torch.no_grad():
        assert torch.equal(bb.encode(obs).tokens, rebuilt.encode(obs).tokens)
