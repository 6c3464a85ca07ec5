"""TimmBackbone on its ``tiny`` preset: the real timm + transformers classes at toy sizes."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import safetensors.torch
import timm
import torch

from plug_vla.backbones.timm import TimmBackbone, TimmBackboneConfig, random_shift, split_words
from plug_vla.core.config import bind
from plug_vla.core.contracts import CameraSpec, Features, Observation, Schema
from plug_vla.core.registry import BACKBONES

CAMS = ("front", "wrist")
SCHEMA = Schema(
    cameras=(
        CameraSpec("front", "observation.images.front", (3, 40, 40)),
        CameraSpec("wrist", "observation.images.wrist", (3, 40, 40), optional=True),
    ),
    state_dim=10,
    action_dim=4,
)
TASKS = ["pick up the red cube", "pick up the blue cube"]


def make_backbone(seed: int = 0, **overrides: object) -> TimmBackbone:
    torch.manual_seed(seed)
    cfg = bind(TimmBackboneConfig, {"preset": "tiny", **overrides}, where="backbone")
    return TimmBackbone(cfg, SCHEMA)


def make_obs(b: int = 4, seed: int = 1, instructions: tuple[str, ...] | None = None) -> Observation:
    g = torch.Generator().manual_seed(seed)
    return Observation(
        images={c: torch.randint(0, 256, (b, 3, 40, 40), generator=g, dtype=torch.uint8) for c in CAMS},
        image_masks={c: torch.ones(b, dtype=torch.bool) for c in CAMS},
        state=torch.randn(b, 10, generator=g),
        instruction=instructions or tuple(TASKS[i % 2] for i in range(b)),
    )


def perturb_film(bb: TimmBackbone, seed: int = 3) -> None:
    """FiLM starts at identity (zero init); give it weights so conditioning is visible in a test."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for film in bb.film or []:
            film.proj.weight.copy_(torch.randn(film.proj.weight.shape, generator=g) * 0.5)


def test_registered_under_timm() -> None:
    assert BACKBONES.get("timm") is TimmBackbone


def test_presets_resolve_and_explicit_keys_win() -> None:
    cfg = bind(TimmBackboneConfig, {"preset": "tiny", "feature_dim": 48})
    assert cfg.model == "test_resnet" and cfg.image_size == 32 and cfg.feature_dim == 48
    demo = bind(TimmBackboneConfig, {"preset": "demo"})
    assert demo.model == "test_convnext" and demo.feature_stage == 2 and demo.film and demo.random_shift == 4
    assert bind(TimmBackboneConfig, {"preset": "demo", "random_shift": 0}).random_shift == 0
    assert bind(TimmBackboneConfig, {}).random_shift == 0
    with pytest.raises(ValueError, match="preset"):
        TimmBackboneConfig(preset="nope")


def test_features_shapes_dtype_and_mask() -> None:
    bb = make_backbone()
    bb.fit_text(TASKS)
    obs = make_obs(4)
    obs.check(SCHEMA)
    feats = bb.encode(obs)
    assert isinstance(feats, Features)
    n_img = bb.preprocessing.image_tokens
    assert n_img == bb.grid[0] * bb.grid[1] > 0
    assert (
        tuple(feats.tokens.shape)
        == (4, 2 * n_img + bb.max_text_len, bb.feature_dim)
        == (4, bb.num_tokens, 32)
    )
    assert feats.tokens.dtype == torch.float32 and feats.mask.dtype == torch.bool
    feats.check(bb.feature_dim)
    assert feats.mask[:, : 2 * n_img].all()
    # text part: [CLS] pick up the red cube [SEP] = 7 real tokens, the rest is padding
    assert feats.mask[:, 2 * n_img :].sum(1).tolist() == [7, 7, 7, 7]
    assert torch.isfinite(feats.tokens).all()
    assert bb.preprocessing.image_size == (32, 32)
    assert not bb.has_language_model and not bb.supports_layer_kv


def test_masked_and_missing_cameras() -> None:
    bb = make_backbone().eval()
    bb.fit_text(TASKS)
    n_img = bb.preprocessing.image_tokens
    obs = make_obs(3)
    masks = {"front": torch.ones(3, dtype=torch.bool), "wrist": torch.tensor([True, False, True])}
    obs = Observation(obs.images, masks, obs.state, obs.instruction)
    feats = bb.encode(obs)
    wrist = feats.mask[:, n_img : 2 * n_img]
    assert wrist[0].all() and not wrist[1].any() and wrist[2].all()
    assert feats.mask[:, :n_img].all()
    # the pixels of a masked camera cannot leak into the features (eval mode: no batch statistics)
    images = dict(obs.images)
    images["wrist"] = images["wrist"].clone()
    images["wrist"][1] = 255 - images["wrist"][1]
    again = bb.encode(Observation(images, masks, obs.state, obs.instruction))
    torch.testing.assert_close(again.tokens, feats.tokens, rtol=0, atol=0)

    # an optional camera absent from the batch keeps the token layout, fully masked
    absent = Observation(
        {"front": obs.images["front"]}, {"front": masks["front"]}, obs.state, obs.instruction
    )
    absent.check(SCHEMA)
    f2 = bb.encode(absent)
    assert f2.tokens.shape == feats.tokens.shape
    assert not f2.mask[:, n_img : 2 * n_img].any() and f2.mask[:, :n_img].all()
    torch.testing.assert_close(f2.tokens[:, :n_img], feats.tokens[:, :n_img])


def test_gradients_reach_vision_text_and_film() -> None:
    bb = make_backbone()
    bb.fit_text(TASKS)
    perturb_film(bb)
    bb.encode(make_obs(4)).tokens.square().mean().backward()
    for prefix in ("vision.", "text.embeddings.word_embeddings", "film.0.", "image_proj.", "text_proj."):
        grads = [p.grad for n, p in bb.named_parameters() if n.startswith(prefix)]
        assert grads and any(g is not None and g.abs().sum() > 0 for g in grads), prefix


def test_film_makes_vision_depend_on_the_instruction() -> None:
    n_img = make_backbone().preprocessing.image_tokens
    red, blue = make_obs(2, instructions=(TASKS[0],) * 2), make_obs(2, instructions=(TASKS[1],) * 2)
    for film in (True, False):
        bb = make_backbone(film=film).eval()
        bb.fit_text(TASKS)
        perturb_film(bb)
        a = bb.encode(red).tokens[:, : 2 * n_img]
        b = bb.encode(blue).tokens[:, : 2 * n_img]
        if film:
            assert (a - b).abs().max() > 1e-3, "FiLM did not condition the camera tokens on the instruction"
        else:
            torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_deepcopy_keeps_film_bound_to_the_copy() -> None:
    """EMA copies are made with deepcopy: the copy's FiLM hooks must read the copy's FiLM state."""
    bb = make_backbone().eval()
    bb.fit_text(TASKS)
    perturb_film(bb)
    obs = make_obs(2)
    before = bb.encode(obs).tokens
    ema = copy.deepcopy(bb)
    torch.testing.assert_close(ema.encode(obs).tokens, before, rtol=0, atol=0)
    with torch.no_grad():
        for film in bb.film or []:
            film.proj.weight.zero_()
    torch.testing.assert_close(ema.encode(obs).tokens, before, rtol=0, atol=0)
    assert (bb.encode(obs).tokens - before).abs().max() > 1e-4


def test_save_assets_rebuilds_identically(tmp_path: Path) -> None:
    bb = make_backbone(seed=0).eval()
    assert bb.fit_text([*TASKS, "Pick up the mauve cube!"]) == 2  # "mauve", "!"
    perturb_film(bb)
    bb.save_assets(tmp_path)
    assert (tmp_path / "tokenizer" / "tokenizer.json").is_file() and (tmp_path / "text_config.json").is_file()
    rebuilt = TimmBackbone(bb.config, SCHEMA, assets=tmp_path).eval()
    assert len(rebuilt.tokenizer) == len(bb.tokenizer)
    rebuilt.load_state_dict(bb.state_dict(), strict=True)
    obs = make_obs(3, instructions=("pick up the mauve cube!", TASKS[0], "pick up the cube"))
    a, b = bb.encode(obs), rebuilt.encode(obs)
    torch.testing.assert_close(a.tokens, b.tokens, rtol=0, atol=0)
    assert torch.equal(a.mask, b.mask)
    # a different random init but the same architecture: only the saved weights make them equal
    other = TimmBackbone(bb.config, SCHEMA, assets=tmp_path).eval()
    assert (other.encode(obs).tokens - a.tokens).abs().max() > 1e-3


def test_tokenizer_round_trip(tmp_path: Path) -> None:
    bb = make_backbone()
    assert bb.fit_text(TASKS) == 0  # every word is in the base vocabulary
    assert bb.fit_text(["Stack the teal cylinder"]) == 3
    assert bb.fit_text(["stack THE Teal cylinder"]) == 0  # lower-cased, already known
    assert split_words("Pick up the RED cube.") == ["pick", "up", "the", "red", "cube", "."]
    ids, mask = bb.tokenize(["Pick up the RED cube."], "cpu")
    assert ids.shape == (1, bb.max_text_len) and int(mask.sum()) == 8
    assert bb.tokenizer.decode(ids[0][mask[0]], skip_special_tokens=True) == "pick up the red cube ."
    unk = bb.tokenizer.unk_token_id
    ids2, _ = bb.tokenize(["pick up the zebra"], "cpu")
    assert unk in ids2[0].tolist()
    long_ids, long_mask = bb.tokenize([" ".join(["cube"] * 50)], "cpu")
    assert long_ids.shape == (1, bb.max_text_len) and bool(long_mask.all())
    bb.save_assets(tmp_path)
    rebuilt = TimmBackbone(bb.config, SCHEMA, assets=tmp_path)
    for text in ["Stack the teal cylinder", "pick up the zebra", "pick up the red cube"]:
        assert torch.equal(bb.tokenize([text], "cpu")[0], rebuilt.tokenize([text], "cpu")[0])


def test_fit_text_keeps_existing_embedding_rows() -> None:
    bb = make_backbone()
    old = bb.text.get_input_embeddings().weight.detach().clone()
    bb.fit_text(["grab the violet sphere"])
    new = bb.text.get_input_embeddings().weight
    assert new.shape[0] == old.shape[0] + 3 == len(bb.tokenizer) == bb.text.config.vocab_size
    torch.testing.assert_close(new[: old.shape[0]], old, rtol=0, atol=0)


@pytest.mark.parametrize("layout", ["file", "folder"])
def test_loads_local_weights_with_timms_loader(tmp_path: Path, layout: str) -> None:
    torch.manual_seed(123)
    src = timm.create_model("test_resnet", pretrained=False)
    with torch.no_grad():
        for p in src.parameters():
            p.add_(torch.randn_like(p) * 0.1)  # unlike any fresh init
    if layout == "file":
        path = tmp_path / "weights.safetensors"
        safetensors.torch.save_file(src.state_dict(), str(path))
    else:
        path = tmp_path / "test_resnet"
        timm.models.save_for_hf(src, str(path), safe_serialization=True)
        assert (path / "config.json").is_file() and (path / "model.safetensors").is_file()
    bb = make_backbone(seed=7, pretrained=str(path))
    want = src.state_dict()
    got = {k: v for k, v in bb.vision.state_dict().items() if "num_batches_tracked" not in k}
    assert got, "no vision weights"
    for k, v in got.items():
        assert k in want, k
        torch.testing.assert_close(v, want[k], rtol=0, atol=0, msg=k)


def test_missing_local_weights_fail_before_any_download(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no local weights"):
        make_backbone(pretrained=str(tmp_path / "absent.safetensors"))


def test_freeze_patterns() -> None:
    bb = make_backbone(freeze=["vision.*"])
    assert all(not p.requires_grad for n, p in bb.named_parameters() if n.startswith("vision."))
    assert all(p.requires_grad for n, p in bb.named_parameters() if not n.startswith("vision."))


def test_random_shift_is_train_only() -> None:
    x = torch.arange(2 * 3 * 8 * 8, dtype=torch.float32).view(2, 3, 8, 8)
    torch.manual_seed(0)
    y = random_shift(x, 2)
    assert y.shape == x.shape
    # each image is a crop of its replicate-padded self: rows/cols step like the original's
    assert torch.equal(
        y[:, :, 1:, :] - y[:, :, :-1, :] >= 0, torch.ones_like(y[:, :, 1:, :], dtype=torch.bool)
    )
    bb = make_backbone(random_shift=4)
    bb.fit_text(TASKS)
    obs = make_obs(2)
    bb.eval()
    torch.testing.assert_close(bb.encode(obs).tokens, bb.encode(obs).tokens, rtol=0, atol=0)
    bb.train()
    torch.manual_seed(1)
    a = bb.encode(obs).tokens
    torch.manual_seed(2)
    b = bb.encode(obs).tokens
    assert (a - b).abs().max() > 1e-4


@pytest.mark.parametrize(
    ("model", "stage"),
    [("test_vit", None), ("test_mambaout", None), ("test_efficientnet", 3)],
    ids=["vit-getter-net", "nhwc-stages", "efficientnet-features"],
)
def test_other_timm_families_and_film(model: str, stage: int | None) -> None:
    """FiLM and tokenization work across timm's feature wrappers (ViT blocks, NHWC stages, ...)."""
    bb = make_backbone(model=model, feature_stage=stage).eval()
    bb.fit_text(TASKS)
    perturb_film(bb)
    n_img = bb.preprocessing.image_tokens
    feats = bb.encode(make_obs(2))
    assert tuple(feats.tokens.shape) == (2, bb.num_tokens, bb.feature_dim) and n_img > 0
    red, blue = make_obs(2, instructions=(TASKS[0],) * 2), make_obs(2, instructions=(TASKS[1],) * 2)
    assert (bb.encode(red).tokens[:, :n_img] - bb.encode(blue).tokens[:, :n_img]).abs().max() > 1e-3


def test_film_stem_conditions_the_stem_and_keeps_stage_keys() -> None:
    """``film_stem`` adds one FiLM after the stem (appended, so older policies' film.0..n-1 keys still
    load); it needs a net with a stem and FiLM switched on, and says which key is wrong otherwise."""
    kw = dict(preset="demo", image_size=32)  # test_convnext: stem (4x4 patchify + norm), then stages
    plain, stem = make_backbone(**kw), make_backbone(**kw, film_stem=True)
    n = len(plain.film or [])
    assert len(stem.film or []) == n + 1 and stem.film[-1].channels == 24  # test_convnext's stem width
    missing, unexpected = stem.load_state_dict(plain.state_dict(), strict=False)
    assert unexpected == [] and sorted(missing) == [f"film.{n}.proj.bias", f"film.{n}.proj.weight"]

    stem.fit_text(TASKS)
    stem.eval()
    with torch.no_grad():  # only the stem's FiLM conditions: the stages' stay at identity
        stem.film[-1].proj.weight.copy_(torch.randn(stem.film[-1].proj.weight.shape) * 0.5)
    n_img = stem.preprocessing.image_tokens
    red, blue = make_obs(2, instructions=(TASKS[0],) * 2), make_obs(2, instructions=(TASKS[1],) * 2)
    diff = stem.encode(red).tokens[:, : 2 * n_img] - stem.encode(blue).tokens[:, : 2 * n_img]
    assert diff.abs().max() > 1e-3
    stem.encode(red).tokens.square().mean().backward()
    assert stem.film[-1].proj.weight.grad.abs().sum() > 0

    # test_resnet: its first feature stage (act1) is the stem, already conditioned: nothing added
    assert len(make_backbone(film_stem=True).film or []) == len(make_backbone().film or [])
    with pytest.raises(ValueError, match="film_stem needs backbone.film"):
        make_backbone(**kw, film=False, film_stem=True)
