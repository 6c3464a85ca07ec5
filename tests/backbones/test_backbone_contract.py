"""The backbone contract over EVERY registered backbone (timm and the transformers VLMs), tiny presets.

Features shapes and dtype, the camera mask, prefix-cache (per-layer K/V) support as declared, and a
save -> rebuild -> load round trip (assets folder + safetensors, as a policy directory stores it)
that gives bit-identical outputs. Backbone-specific behaviour lives in test_timm.py and test_vlm_*.py.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from plug_vla.backbones.base import Backbone
from plug_vla.compose.components import head_spec
from plug_vla.core.config import bind
from plug_vla.core.contracts import ActionTarget, ContractError, Features
from plug_vla.core.registry import BACKBONES, HEADS
from tests.backbones.vlm_util import IMAGE_SIZE, observation, schema

NAMES = BACKBONES.names()
TASKS = ("pick up the red cube", "open the top drawer, then close it")


def build(name: str, seed: int = 0, assets: Path | None = None, **over: object) -> Backbone:
    cls = BACKBONES.get(name)
    node = {"preset": "tiny", **({"image_size": IMAGE_SIZE[name]} if name in IMAGE_SIZE else {}), **over}
    torch.manual_seed(seed)
    bb = cls(bind(cls.Config, node, where="backbone"), schema(), assets=assets)
    if hasattr(bb, "fit_text") and assets is None:
        bb.fit_text(list(TASKS))
    return bb.eval()


def test_every_backbone_is_covered() -> None:
    assert {"timm", "qwen3_vl", "qwen2_5_vl", "smolvlm", "paligemma"} <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_features_shapes_dtype_and_mask(name: str) -> None:
    bb = build(name)
    assert isinstance(bb, Backbone)
    obs = observation(2, wrist_mask=[True, False])
    obs = replace(obs, instruction=(TASKS[0], TASKS[0]))  # same text: masks differ by the camera only
    with torch.no_grad():
        f = bb.encode(obs, want_layer_kv=bb.supports_layer_kv)
    assert isinstance(f, Features)
    f.check(bb.feature_dim)
    b, n, c = f.tokens.shape
    assert (b, c) == (2, bb.feature_dim) and n > 0
    assert f.tokens.dtype == torch.float32 and torch.isfinite(f.tokens).all()
    assert f.mask.dtype == torch.bool and tuple(f.mask.shape) == (b, n)
    # item 1's (optional) wrist camera is masked: it has fewer valid tokens, by whole image blocks
    img = bb.preprocessing.image_tokens
    assert img > 0 and int(f.mask[0].sum() - f.mask[1].sum()) == img
    p = bb.preprocessing
    assert len(p.image_size) == 2 and all(s > 0 for s in p.image_size)
    assert "{instruction}" in p.prompt_template


@pytest.mark.parametrize("name", NAMES)
def test_prefix_cache_support_is_as_declared(name: str) -> None:
    """A backbone declaring ``supports_layer_kv`` hands over per-layer K/V (and a prefix cache); one
    that does not is refused by a head that needs them, at build time."""
    bb = build(name)
    obs = observation(2)
    spec = head_spec(bb, bb.schema)
    flow = HEADS.get("flow")
    cfg = bind(flow.Config, {"preset": "tiny", "attend": "layer_kv"})
    if not bb.supports_layer_kv:
        assert bb.num_layers_exposed() == 0
        with pytest.raises(ContractError, match="layer_kv"):
            flow(cfg, spec)
        return
    with torch.no_grad():
        f = bb.encode(obs, want_layer_kv=True)
    assert len(f.layer_kv) == bb.num_layers_exposed() == spec.backbone_layers > 0
    for k, v in f.layer_kv:
        assert k.shape == v.shape and k.shape[0] == 2 and k.shape[2] == f.tokens.shape[1]
        assert k.shape[1] * k.shape[3] == spec.backbone_kv_dim
    assert f.cache is not None
    head = flow(cfg, spec)
    g = torch.Generator().manual_seed(0)
    target = ActionTarget(
        torch.rand(2, head.horizon, 3, generator=g), torch.zeros(2, head.horizon, dtype=torch.bool)
    )
    assert torch.isfinite(head.loss(f, obs, target).loss)


@pytest.mark.parametrize("name", NAMES)
def test_save_and_load_give_identical_outputs(name: str, tmp_path: Path) -> None:
    bb = build(name, seed=0)
    bb.save_assets(tmp_path / "assets")
    save_file({k: v.contiguous() for k, v in bb.state_dict().items()}, str(tmp_path / "w.safetensors"))
    rebuilt = build(name, seed=1, assets=tmp_path / "assets")  # another init: weights must come from the file
    obs = observation(2, wrist_mask=[True, False])
    kv = bb.supports_layer_kv
    with torch.no_grad():
        before = rebuilt.encode(obs, want_layer_kv=kv).tokens
        missing, unexpected = rebuilt.load_state_dict(load_file(str(tmp_path / "w.safetensors")), strict=True)
        assert not missing and not unexpected
        a, b = bb.encode(obs, want_layer_kv=kv), rebuilt.encode(obs, want_layer_kv=kv)
    assert (before - a.tokens).abs().max() > 1e-4, "the rebuilt backbone matched before loading weights"
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.mask, b.mask)
    for (ka, va), (kb, vb) in zip(a.layer_kv, b.layer_kv, strict=True):
        assert torch.equal(ka, kb) and torch.equal(va, vb)
    assert rebuilt.preprocessing == bb.preprocessing
    if hasattr(bb, "tied_aliases"):  # tied weights (Qwen2.5-VL-3B, PaliGemma): one tensor saved, tie kept
        names = dict(rebuilt.named_parameters(remove_duplicate=False))
        for alias, first in bb.tied_aliases().items():
            assert alias not in bb.state_dict() and names[alias] is names[first]
    other = replace(obs, instruction=tuple(reversed(obs.instruction)))
    with torch.no_grad():
        assert torch.equal(bb.encode(other).tokens, rebuilt.encode(other).tokens)
