"""FAST through every VLM backbone's own language model: a valid chunk, not a fallback.

tests/backbones/test_vlm_heads.py checks the chunk's shape only; with untrained tiny weights every
decoded sequence there is invalid and the head falls back to zeros, so a broken token path (wrong
vocabulary tail, the state token dropped, the prefix cache misused) still passes. Here one tiny
backbone + FAST head per VLM is overfit (shared by the tests of that backbone) on two distinct
chunks until greedy decoding is valid for both; then the decoded actions must match the targets
within the tokenizer's quantization bound, and cached decoding must give the same TOKEN IDS as a
loop that recomputes every generated token from scratch.
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch

from plug_vla.core.config import bind
from plug_vla.core.contracts import ActionTarget, Observation
from plug_vla.core.registry import BACKBONES, HEADS
from plug_vla.heads.base import HeadSpec
from plug_vla.heads.fast import FastHead
from tests.backbones.vlm_util import IMAGE_SIZE, observation, schema, vlm_names
from tests.heads.kit import smooth_chunks

H, D, B = 8, 3, 2
MAX_STEPS, CHECK_EVERY = 400, 20


@dataclass
class Overfit:
    backbone: torch.nn.Module
    head: FastHead
    obs: Observation
    target: ActionTarget
    steps: int


def build(name: str) -> tuple[torch.nn.Module, FastHead]:
    cls = BACKBONES.get(name)
    torch.manual_seed(0)
    # a vocabulary large enough for the tiny FAST tokenizer's ids past 128 reserved ones
    over = {"preset": "tiny", "image_size": IMAGE_SIZE[name], "config": {"text_config": {"vocab_size": 1024}}}
    bb = cls(bind(cls.Config, {**over, "lm_reserved_tail": 128}), schema())
    spec = HeadSpec(
        feature_dim=bb.feature_dim,
        action_dim=D,
        state_dim=4,
        backbone_has_lm=bb.has_language_model,
        backbone_layers=bb.num_layers_exposed(),
        backbone_kv_dim=bb.kv_dim,
    )
    hcls = HEADS.get("fast")
    head = hcls(bind(hcls.Config, {"preset": "tiny", "horizon": H}), spec)
    assert isinstance(head, FastHead) and head.use_lm, "a VLM backbone's FAST head decodes with its LM"
    return bb, head


@pytest.fixture(scope="module", params=vlm_names())
def overfit(request: pytest.FixtureRequest) -> Overfit:
    torch.set_num_threads(1)
    bb, head = build(request.param)
    actions = smooth_chunks(B, H, D, seed=21)
    head.fit(smooth_chunks(256, H, D, seed=22))
    target = ActionTarget(actions=actions, is_pad=torch.zeros(B, H, dtype=torch.bool))
    obs = observation(B, wrist_mask=[True, False])
    opt = torch.optim.AdamW([*bb.parameters(), *head.parameters()], lr=3e-3)
    for step in range(1, MAX_STEPS + 1):
        bb.train(), head.train()
        opt.zero_grad()
        head.loss(bb.encode(obs, want_layer_kv=True), obs, target).loss.backward()
        opt.step()
        if step % CHECK_EVERY == 0:
            bb.eval(), head.eval()
            head.reset()
            with torch.no_grad():
                chunk = head.sample(bb.encode(obs, want_layer_kv=True), obs)
            if bool(chunk.valid.all()) and float((chunk.actions - actions).abs().max()) <= bound(head):
                print(f"\n{request.param}: FAST overfit decodes both chunks after {step} steps")
                return Overfit(bb.eval(), head.eval(), obs, target, step)
    pytest.fail(f"{request.param}: FAST did not decode both target chunks within {MAX_STEPS} steps")


def bound(head: FastHead) -> float:
    return float(head.tokenizer.error_bound()) + 1e-5


def test_greedy_decoding_gives_a_valid_chunk_matching_the_target(overfit: Overfit) -> None:
    head, bb = overfit.head, overfit.backbone
    head.reset()
    with torch.no_grad():
        chunk = head.sample(bb.encode(overfit.obs, want_layer_kv=True), overfit.obs)
    assert chunk.valid.tolist() == [True, True]
    err = (chunk.actions - overfit.target.actions).abs().amax(dim=(1, 2))
    assert (err <= bound(head)).all(), f"max |decoded - target| per item {err.tolist()} > {bound(head)}"
    # the two targets differ by far more than the bound: each item decoded its own chunk
    assert float((overfit.target.actions[0] - overfit.target.actions[1]).abs().max()) > 4 * bound(head)


def test_cached_decoding_gives_the_token_ids_of_uncached_decoding(overfit: Overfit) -> None:
    head, bb, obs = overfit.head, overfit.backbone, overfit.obs
    with torch.no_grad():
        feats = bb.encode(obs, want_layer_kv=True)
        cached = head.generate(feats, obs)
        lm = feats.lm
        assert lm is not None
        tail, allowed = head._tail(lm, torch.device("cpu")), head._allowed(torch.device("cpu"))
        bos = torch.full((B, 1), int(tail[head.bos]), dtype=torch.long)
        ids = torch.zeros(B, 0, dtype=torch.long)
        for _ in range(head.max_tokens):  # every generated token recomputed: no cache across steps
            embeds = torch.cat([head._lm_prefix(lm, obs, bos), lm.embed(tail[ids])], dim=1)
            logits, _ = lm.step(embeds, None)
            nxt = logits[:, -1][..., tail].float().masked_fill(~allowed, float("-inf")).argmax(-1)
            ids = torch.cat([ids, nxt[:, None]], dim=1)
            if bool((ids == head.eos).any(dim=1).all()):
                break
    uncached = [row[: row.index(head.eos)] if head.eos in row else row for row in ids.tolist()]
    assert cached == uncached
    assert all(len(row) > 0 for row in cached)
    assert head.tokenizer.decode(cached)[1].tolist() == [True, True]  # ids of valid chunks, not fallbacks
