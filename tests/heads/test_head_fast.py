"""FAST tokenizer and head: round-trip bound, malformed sequences, assets, KV cache, the VLM path."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from plug_vla.core.config import bind
from plug_vla.core.contracts import Features
from plug_vla.heads.base import HeadSpec
from plug_vla.heads.fast import FastHead, FastLM, HFCausalLMHandle
from plug_vla.heads.fast_tokenizer import FastTokenizer, dct_matrix, fit_tokenizer
from tests.heads.kit import SPEC, build_head, make_features, make_obs, make_target, smooth_chunks

H, D = 16, 4


@pytest.fixture(scope="module")
def tok() -> FastTokenizer:
    return fit_tokenizer(smooth_chunks(1024, H, D, seed=0), vocab_size=512, scale=10.0)


def test_dct_is_orthonormal_and_matches_scipy() -> None:
    m = dct_matrix(H)
    np.testing.assert_allclose(m @ m.T, np.eye(H), atol=1e-12)
    fft = pytest.importorskip("scipy.fft")
    x = np.random.default_rng(0).normal(size=(H, D))
    np.testing.assert_allclose(m @ x, fft.dct(x, type=2, norm="ortho", axis=0), atol=1e-12)


def test_flattening_is_frequency_major(tok: FastTokenizer) -> None:
    const = torch.full((1, H, D), 0.5)
    ints = tok.quantize(const)[0]
    assert (ints[:D] != 0).all() and (ints[D:] == 0).all()  # only every dim's DC term survives


def test_round_trip_stays_within_the_quantization_bound(tok: FastTokenizer) -> None:
    x = smooth_chunks(256, H, D, seed=1)  # held out from the fit data
    ids, clipped = tok.encode(x)
    y, valid = tok.decode(ids)
    assert clipped == 0 and valid.all()
    err = np.abs(y - x.double().numpy())
    scale = tok.scale
    # per element: (1/2s) max_n sum_k |DCT[k, n]|  <=  sqrt(T)/(2s); RMS over time per dim: 1/(2s)
    assert err.max() <= tok.error_bound() + 1e-9
    assert tok.error_bound() <= math.sqrt(H) / (2 * scale) + 1e-12
    rms = np.sqrt((err**2).mean(axis=1))
    assert rms.max() <= 1 / (2 * scale) + 1e-9
    stats = tok.compression(x)
    print(
        f"\nFAST H={H} D={D} scale={scale} vocab={tok.vocab_size}: {stats['tokens_per_chunk']:.1f} tokens/chunk "
        f"vs {H * D} values -> ratio {stats['ratio']:.2f}; max |err| {err.max():.4f} "
        f"(bound {tok.error_bound():.4f}), max RMS {rms.max():.4f} (bound {1 / (2 * scale):.3f})"
    )
    assert stats["ratio"] > 1.5


def test_malformed_sequences_are_flagged_not_raised(tok: FastTokenizer) -> None:
    x = smooth_chunks(2, H, D, seed=2)
    good, _ = tok.encode(x)
    half_byte = tok.bpe.token_to_id("Ã")  # byte 0xC3 alone: an incomplete UTF-8 sequence
    bad = [
        [],  # nothing generated
        good[0][:-1],  # one token short
        good[0] + good[1],  # too long
        [tok.vocab_size + 3],  # id outside the BPE
        [-1],
        [half_byte] * (H * D),  # invalid UTF-8 -> replacement characters
        good[1],
    ]
    y, valid = tok.decode(bad)
    assert valid.tolist() == [False] * 6 + [True]
    assert (y[:6] == 0).all() and np.abs(y[6] - x[1].double().numpy()).max() <= tok.error_bound() + 1e-9


def test_tokenizer_save_load(tok: FastTokenizer, tmp_path: Path) -> None:
    tok.save(tmp_path)
    again = FastTokenizer.load(tmp_path)
    x = smooth_chunks(8, H, D, seed=3)
    assert again.encode(x) == tok.encode(x)
    assert again.error_bound() == tok.error_bound()


def test_head_assets_round_trip(tmp_path: Path) -> None:
    head = build_head("fast").eval()
    head.save_assets(tmp_path)
    cfg = bind(FastHead.Config, {"preset": "tiny"})
    again = FastHead(cfg, SPEC, assets=tmp_path)
    again.load_state_dict(head.state_dict())
    again.eval()
    feats, obs = make_features(2), make_obs(2)
    torch.testing.assert_close(head.sample(feats, obs).actions, again.sample(feats, obs).actions)


def test_head_fallback_flags_and_holds(monkeypatch: pytest.MonkeyPatch) -> None:
    head = build_head("fast").eval()
    x = smooth_chunks(2, head.horizon, SPEC.action_dim, seed=4)
    good, _ = head.tokenizer.encode(x)
    feats, obs = make_features(2), make_obs(2)
    monkeypatch.setattr(head, "generate", lambda f, o: [[], good[1]])
    first = head.sample(feats, obs)
    assert first.valid.tolist() == [False, True]
    assert (first.actions[0] == 0).all()  # nothing valid yet to hold
    monkeypatch.setattr(head, "generate", lambda f, o: [good[0][:-1], [head.tokenizer.vocab_size + 1]])
    second = head.sample(feats, obs)
    assert second.valid.tolist() == [False, False]
    torch.testing.assert_close(second.actions[1], first.actions[1, -1].expand(head.horizon, -1))
    head.config.fallback = "zeros"
    assert (head.sample(feats, obs).actions == 0).all()


def test_cached_greedy_decoding_matches_uncached() -> None:
    head = build_head("fast").eval()
    feats, obs = make_features(2), make_obs(2)
    cached = head.generate(feats, obs)
    dec = head.decoder
    allowed = head._allowed(feats.tokens.device)
    memory, mmask = dec.memory(feats, obs.state)
    seq = torch.full((2, 1), head.bos, dtype=torch.long)
    with torch.no_grad():
        for _ in range(head.max_tokens):
            logits, _ = dec(seq, memory, mmask)  # full recomputation, no KV cache
            nxt = logits[:, -1].masked_fill(~allowed, float("-inf")).argmax(-1)
            seq = torch.cat([seq, nxt[:, None]], dim=1)
            if bool((seq == head.eos).any(dim=1).all()):
                break
    uncached = [[t for t in row[1:]] for row in seq.tolist()]
    uncached = [row[: row.index(head.eos)] if head.eos in row else row for row in uncached]
    assert cached == uncached


# -- the VLM path: a tiny real transformers causal LM behind the FastLM protocol ----------------------
LM_VOCAB = 512


@pytest.fixture(scope="module")
def tiny_lm() -> torch.nn.Module:
    from transformers import LlamaConfig, LlamaForCausalLM

    torch.manual_seed(0)
    cfg = LlamaConfig(
        vocab_size=LM_VOCAB,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=1,
        max_position_embeddings=1024,
    )
    return LlamaForCausalLM(cfg).eval()


def lm_features(lm: torch.nn.Module, b: int, with_cache: bool, requires_grad: bool = False) -> Features:
    feats = make_features(b, requires_grad=requires_grad)
    cache = None
    if with_cache:  # what a VLM backbone would hand over: the prefix already run with use_cache
        with torch.no_grad():
            cache = lm(
                inputs_embeds=feats.tokens, attention_mask=feats.mask.long(), use_cache=True
            ).past_key_values
    handle = HFCausalLMHandle(lm, feats.tokens, feats.mask, prefix_cache=cache)
    return Features(tokens=feats.tokens, mask=feats.mask, lm=handle, cache=cache)


LM_SPEC = HeadSpec(feature_dim=32, action_dim=SPEC.action_dim, state_dim=SPEC.state_dim, backbone_has_lm=True)


def test_lm_handle_satisfies_the_protocol(tiny_lm: torch.nn.Module) -> None:
    assert isinstance(lm_features(tiny_lm, 2, False).lm, FastLM)


def test_lm_path_trains_decodes_and_stays_in_the_vocab_tail(tiny_lm: torch.nn.Module) -> None:
    head = build_head("fast", spec=LM_SPEC)
    assert head.decoder is None
    feats = lm_features(tiny_lm, 3, with_cache=False, requires_grad=True)
    obs, target = make_obs(3), make_target(3, head.horizon)
    out = head.loss(feats, obs, target)
    out.loss.backward()
    assert torch.isfinite(out.loss) and feats.tokens.grad is not None and feats.tokens.grad.abs().sum() > 0

    tail = head._tail(feats.lm, torch.device("cpu"))
    assert int(tail.max()) == LM_VOCAB - 1 - 128 and int(tail.min()) == LM_VOCAB - 1 - 128 - (
        head.num_ids - 1
    )

    head.eval()
    a = head.sample(lm_features(tiny_lm, 3, with_cache=False), obs)
    b = head.sample(lm_features(tiny_lm, 3, with_cache=True), obs)  # prefix cache forked, not rerun
    assert a.actions.shape == (3, head.horizon, SPEC.action_dim) and a.valid.shape == (3,)
    torch.testing.assert_close(a.actions, b.actions)
    assert a.valid.tolist() == b.valid.tolist()


def test_lm_path_leaves_the_backbone_prefix_cache_alone(tiny_lm: torch.nn.Module) -> None:
    head = build_head("fast", spec=LM_SPEC).eval()
    feats = lm_features(tiny_lm, 2, with_cache=True)
    before = feats.cache.get_seq_length()
    head.sample(feats, make_obs(2))
    head.loss(feats, make_obs(2), make_target(2, head.horizon))
    assert feats.cache.get_seq_length() == before


def test_lm_path_overfits(tiny_lm: torch.nn.Module) -> None:
    import copy

    lm = copy.deepcopy(tiny_lm).train()
    head = build_head("fast", spec=LM_SPEC)
    obs, target = make_obs(2), make_target(2, head.horizon, seed=9)
    base = make_features(2)
    feats = Features(tokens=base.tokens, mask=base.mask, lm=HFCausalLMHandle(lm, base.tokens, base.mask))
    opt = torch.optim.AdamW([*head.parameters(), *lm.parameters()], lr=3e-3)
    start = float(head.loss(feats, obs, target).loss.detach())
    for _ in range(150):
        opt.zero_grad()
        loss = head.loss(feats, obs, target).loss
        loss.backward()
        opt.step()
    assert float(loss.detach()) <= start / 10
    head.eval()
    lm.eval()
    chunk = head.sample(feats, obs)
    assert chunk.valid.all()
    assert (chunk.actions - target.actions).abs().max() <= head.tokenizer.error_bound() + 1e-5
