"""FAST token head: actions as discrete FAST tokens, predicted autoregressively.

Two ways to produce the tokens, picked by what the backbone offers (``HeadSpec.backbone_has_lm``):

- the backbone has no language model (e.g. a timm vision tower): the head brings a small causal
  transformer decoder that cross-attends to the backbone features (+ a state token), trained with
  next-token cross-entropy and decoded greedily with a KV cache;
- the backbone is a VLM: FAST ids are mapped into the tail of the LM's vocabulary (openpi's
  convention: FAST id k -> ``vocab_size - 1 - reserved_tail - k``) and decoded with the LM itself,
  through the small ``FastLM`` protocol below (``HFCausalLMHandle`` adapts any transformers causal LM).

A generated sequence that does not decode to a (H, D) chunk never raises: ``ActionChunk.valid`` is
False for that item and the actions come from the configured fallback.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from plug_vla.core.contracts import ActionChunk, ActionTarget, ContractError, Features, HeadLoss, Observation
from plug_vla.heads.base import Head, HeadSpec
from plug_vla.heads.blocks import MLP, Attention, KVProjection, apply_preset
from plug_vla.heads.fast_tokenizer import FastTokenizer, fit_tokenizer

__all__ = ["FastHeadConfig", "FastHead", "FastLM", "HFCausalLMHandle", "fit_tokenizer", "PRESETS"]

IGNORE = -100


@runtime_checkable
class FastLM(Protocol):
    """What the FAST head needs from a VLM backbone (put an object like this in ``Features.lm``).

    The handle is bound to one encoded batch: it knows that batch's prefix (embeddings, padding
    mask and, ideally, the KV cache the backbone computed for it), so the head only appends.

    - ``vocab_size``: width of the LM's logits. FAST ids go to ``vocab_size - 1 - reserved_tail - k``.
    - ``reserved_tail``: ids at the very end of the vocabulary that must stay untouched (special
      tokens); openpi and lerobot skip 128.
    - ``embed(ids)``: (B, L) long -> (B, L, C) input embeddings; C must equal ``HeadSpec.feature_dim``
      (the head projects the robot state to C as well).
    - ``step(embeds, cache)``: run the LM causally on ``embeds`` (B, L, C) placed after the prefix
      (``cache=None``) or after everything ``cache`` covers; return logits (B, L, vocab_size) and a
      cache covering it all. ``step`` may extend a cache it returned earlier (the head never reuses
      an old one) but must leave the backbone's own prefix cache untouched, so ``loss`` and
      ``sample`` can both run on one ``Features``. With ``cache=None`` and gradients enabled it is
      the training forward pass: gradients must flow into the prefix.
    """

    vocab_size: int
    reserved_tail: int

    def embed(self, ids: Tensor) -> Tensor: ...

    def step(self, embeds: Tensor, cache: Any | None) -> tuple[Tensor, Any]: ...


def fork_cache(cache: Any) -> Any:
    """A new transformers ``DynamicCache`` holding the same prefix tensors (appending to it leaves
    the original as it was: DynamicCache concatenates into new tensors)."""
    from transformers import DynamicCache

    if not isinstance(cache, DynamicCache):
        raise TypeError(f"HFCausalLMHandle can fork a DynamicCache, got {type(cache).__name__}")
    new = DynamicCache()
    for i, layer in enumerate(cache.layers):
        new.update(layer.keys, layer.values, i)
    return new


class HFCausalLMHandle:
    """``FastLM`` for a transformers causal LM (anything taking ``inputs_embeds``/``past_key_values``).

    Backbone engineers: build one per ``encode`` call with the prefix embeddings you fed the LM, the
    prefix mask and, if you ran the LM with ``use_cache=True``, its ``past_key_values`` (then the
    prefix is never run twice). Prefix padding may sit anywhere; it is masked out. Suffix positions
    continue after the full prefix length, so right padding leaves a gap in (relative) positions.
    """

    def __init__(
        self,
        model: nn.Module,
        prefix_embeds: Tensor,
        prefix_mask: Tensor,
        prefix_cache: Any = None,
        reserved_tail: int = 128,
    ) -> None:
        self.model = model
        self.prefix_embeds = prefix_embeds
        self.prefix_mask = prefix_mask.bool()
        self.prefix_cache = prefix_cache
        self.reserved_tail = int(reserved_tail)
        self.vocab_size = int(model.get_output_embeddings().weight.shape[0])

    def embed(self, ids: Tensor) -> Tensor:
        return self.model.get_input_embeddings()(ids)

    def step(self, embeds: Tensor, cache: Any | None) -> tuple[Tensor, Any]:
        b, n = embeds.shape[:2]
        ones = torch.ones(b, n, dtype=torch.bool, device=embeds.device)
        if cache is None and self.prefix_cache is None:
            x = torch.cat([self.prefix_embeds.to(embeds.dtype), embeds], dim=1)
            mask = torch.cat([self.prefix_mask, ones], dim=1)
            out = self.model(inputs_embeds=x, attention_mask=mask.long(), use_cache=True)
            return out.logits[:, self.prefix_embeds.shape[1] :], (out.past_key_values, mask)
        if cache is None:
            kv, mask = fork_cache(self.prefix_cache), self.prefix_mask
        else:
            kv, mask = cache
        mask = torch.cat([mask, ones], dim=1)
        out = self.model(inputs_embeds=embeds, attention_mask=mask.long(), past_key_values=kv, use_cache=True)
        return out.logits, (out.past_key_values, mask)


PRESETS: dict[str, dict[str, Any]] = {
    # tests: small decoder, the smallest BPE that still merges (256 byte symbols + 64 merges)
    "tiny": {"horizon": 8, "vocab_size": 320, "width": 32, "depth": 2, "heads": 2},
    # README demo on a 2-core CPU (plug_vla/recipes/head/fast.yaml): a small own decoder
    "demo": {"vocab_size": 1024, "width": 128, "depth": 2, "heads": 4},
    # own decoder over a vision-only backbone
    "base": {"horizon": 10, "vocab_size": 1024, "width": 512, "depth": 6, "heads": 8},
    # pi0-FAST: tokens decoded by the VLM (the decoder fields are then unused)
    "pi0_fast": {"horizon": 10, "vocab_size": 1024, "scale": 10.0},
}


@dataclass
class FastHeadConfig:
    preset: str | None = None
    horizon: int = 10
    vocab_size: int = 1024  # BPE ids requested (>= 257: byte-level symbols come first)
    scale: float = 10.0  # DCT coefficients are multiplied by this before rounding
    min_frequency: int = 2
    # a folder written by ``plug-vla tokenizer fit``: used as is instead of fitting at train time
    tokenizer: str | None = None
    # own decoder (backbones without a language model)
    width: int = 512
    depth: int = 6
    heads: int = 8
    mlp_ratio: float = 4.0
    max_tokens: int = 0  # generation budget incl. the end token; 0 -> 2*H*D + 1 (byte-level worst case)
    fallback: Literal["zeros", "hold"] = "hold"  # "hold": repeat the last action of the last valid chunk
    # VLM mode
    lm_state_token: bool = True  # feed the projected state as one embedding before the action tokens
    lm_full_vocab_loss: bool = False  # cross-entropy over the LM's whole vocabulary instead of FAST ids

    def __post_init__(self) -> None:
        apply_preset(self, PRESETS)


class _DecoderLayer(nn.Module):
    """Pre-norm decoder layer: causal self-attention (KV-cached), cross-attention, MLP."""

    def __init__(self, width: int, heads: int, mlp: int) -> None:
        super().__init__()
        hd = width // heads
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(width), nn.LayerNorm(width), nn.LayerNorm(width)
        self.self_kv = KVProjection(width, heads, hd)
        self.self_attn = Attention(width, heads, hd)
        self.cross_kv = KVProjection(width, heads, hd)
        self.cross_attn = Attention(width, heads, hd)
        self.mlp = MLP(width, mlp)

    def forward(
        self,
        x: Tensor,
        memory: tuple[Tensor, Tensor],
        memory_mask: Tensor,
        past: tuple[Tensor, Tensor] | None,
        causal: Tensor,
    ) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        h = self.norm1(x)
        k, v = self.self_kv(h)
        if past is not None:
            k, v = torch.cat([past[0], k], dim=2), torch.cat([past[1], v], dim=2)
        x = x + self.self_attn(h, k, v, causal)
        x = x + self.cross_attn(self.norm2(x), memory[0], memory[1], memory_mask)
        x = x + self.mlp(self.norm3(x))
        return x, (k, v)


class _FastDecoder(nn.Module):
    """Small causal transformer over FAST ids, conditioned on backbone features + state."""

    def __init__(
        self, feature_dim: int, state_dim: int, num_ids: int, max_len: int, cfg: FastHeadConfig
    ) -> None:
        super().__init__()
        w = cfg.width
        self.mem_norm = nn.LayerNorm(feature_dim)
        self.mem_proj = nn.Linear(feature_dim, w)
        self.state_proj = nn.Linear(state_dim, w)
        self.tok = nn.Embedding(num_ids, w)
        self.pos = nn.Embedding(max_len, w)
        self.layers = nn.ModuleList(
            [_DecoderLayer(w, cfg.heads, int(w * cfg.mlp_ratio)) for _ in range(cfg.depth)]
        )
        self.norm = nn.LayerNorm(w)
        self.out = nn.Linear(w, num_ids)
        nn.init.normal_(self.pos.weight, std=0.02)
        nn.init.normal_(self.tok.weight, std=0.02)

    def memory(self, features: Features, state: Tensor) -> tuple[list[tuple[Tensor, Tensor]], Tensor]:
        """Cross-attention K/V of every layer, computed once per prediction."""
        mem = self.mem_proj(self.mem_norm(features.tokens.to(self.mem_proj.weight.dtype)))
        mem = torch.cat([mem, self.state_proj(state.to(mem.dtype)).unsqueeze(1)], dim=1)
        ones = torch.ones(mem.shape[0], 1, dtype=torch.bool, device=mem.device)
        mask = torch.cat([features.mask, ones], dim=1)[:, None, None, :]
        return [layer.cross_kv(mem) for layer in self.layers], mask

    def forward(
        self,
        ids: Tensor,
        memory: list[tuple[Tensor, Tensor]],
        memory_mask: Tensor,
        past: list[tuple[Tensor, Tensor]] | None = None,
    ) -> tuple[Tensor, list[tuple[Tensor, Tensor]]]:
        start = 0 if past is None else int(past[0][0].shape[2])
        n = ids.shape[1]
        pos = torch.arange(start, start + n, device=ids.device)
        x = self.tok(ids) + self.pos(pos)
        keys = torch.arange(start + n, device=ids.device)
        causal = (keys[None, :] <= pos[:, None])[None, None]
        new_past = []
        for i, layer in enumerate(self.layers):
            x, kv = layer(x, memory[i], memory_mask, None if past is None else past[i], causal)
            new_past.append(kv)
        return self.out(self.norm(x)), new_past


class FastHead(Head):
    """Autoregressive FAST-token action head (own decoder, or the backbone's LM via ``FastLM``)."""

    Config = FastHeadConfig
    needs_fit = True

    def __init__(self, config: FastHeadConfig, spec: HeadSpec, assets: Path | None = None) -> None:
        super().__init__(config, spec, assets)
        h, d = config.horizon, spec.action_dim
        source = assets if FastTokenizer.exists(assets) else config.tokenizer
        if source is not None:
            if not FastTokenizer.exists(source):
                raise ContractError(
                    f"head.tokenizer: no fitted FAST tokenizer in {source} (plug-vla tokenizer fit)"
                )
            tok = FastTokenizer.load(source)
            if (tok.horizon, tok.action_dim) != (h, d):
                raise ContractError(
                    f"FAST tokenizer in {source} was fitted for chunks ({tok.horizon}, {tok.action_dim}), "
                    f"the head predicts ({h}, {d})"
                )
            if tok.vocab_size > config.vocab_size:
                raise ContractError(
                    f"FAST tokenizer in {source} has {tok.vocab_size} ids, head.vocab_size is {config.vocab_size}"
                )
        else:
            tok = FastTokenizer(h, d, config.scale, config.vocab_size, config.min_frequency)
        self.tokenizer = tok
        self.needs_fit = not tok.fitted  # type: ignore[misc]  # per instance: a given tokenizer is kept
        self.bos, self.eos = config.vocab_size, config.vocab_size + 1
        self.num_ids = config.vocab_size + 2
        self.max_tokens = config.max_tokens or 2 * h * d + 1
        self.use_lm = spec.backbone_has_lm
        # decoding with the VLM reuses the prefix K/V the backbone records when asked for layer K/V
        self.wants_layer_kv = self.use_lm  # type: ignore[misc]  # per instance: depends on the backbone
        self.decoder: _FastDecoder | None = None
        self.lm_state: nn.Linear | None = None
        if self.use_lm:
            if config.lm_state_token:
                self.lm_state = nn.Linear(spec.state_dim, spec.feature_dim)
        else:
            self.decoder = _FastDecoder(
                spec.feature_dim, spec.state_dim, self.num_ids, self.max_tokens, config
            )
        self._hold: Tensor | None = None  # last action of the last valid chunk, per batch row
        self.fit_stats: dict[str, float] = {}

    # -- data-dependent part --------------------------------------------------------------------
    def fit(self, action_chunks: Tensor) -> None:
        """Train the BPE on normalized chunks (N, H, D); ``fit_stats`` reports the compression."""
        self.tokenizer.fit(action_chunks)
        self.fit_stats = self.tokenizer.compression(action_chunks)

    def save_assets(self, path: Path) -> None:
        """Write the fitted tokenizer (nothing before ``fit``: an unfitted head has no assets)."""
        if self.tokenizer.fitted:
            self.tokenizer.save(path)

    def accel_parts(self) -> dict[str, Any]:
        """Own decoder: its memory (once per chunk, static) and its token step, which is not static
        (the KV cache grows by one token per step). With a VLM the tokens are decoded by the
        backbone's language model, the backbone's part."""
        from plug_vla.core.accel_parts import AccelPart

        if self.decoder is None:
            return {}
        return {
            "memory": AccelPart(self.decoder, "memory", static=True),
            "decode_step": AccelPart(
                self.decoder, "forward", static=False,
                note="the KV cache grows by one token per step (no static KV cache yet)",
            ),
        }  # fmt: skip

    # -- token plumbing --------------------------------------------------------------------------
    def _teacher_forcing(self, actions: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """Chunks -> decoder inputs [BOS, ids] and targets [ids, EOS] (padded with IGNORE)."""
        seqs, clipped = self.tokenizer.encode(actions)
        seqs = [s[: self.max_tokens - 1] for s in seqs]
        b, n = len(seqs), max(len(s) for s in seqs) + 1
        inp = torch.full((b, n), self.eos, dtype=torch.long)
        tgt = torch.full((b, n), IGNORE, dtype=torch.long)
        inp[:, 0] = self.bos
        for i, s in enumerate(seqs):
            t = torch.tensor(s, dtype=torch.long)
            inp[i, 1 : len(s) + 1] = t
            tgt[i, : len(s)] = t
            tgt[i, len(s)] = self.eos
        lens = torch.tensor([float(len(s)) for s in seqs])
        dev = actions.device
        return (
            inp.to(dev),
            tgt.to(dev),
            {"tokens_per_chunk": lens.mean(), "clipped": torch.tensor(float(clipped))},
        )

    def _allowed(self, device: torch.device) -> Tensor:
        """Ids generation may pick: fitted BPE ids and EOS (never BOS or BPE slots left unused)."""
        ok = torch.zeros(self.num_ids, dtype=torch.bool, device=device)
        ok[: self.tokenizer.vocab_size] = True
        ok[self.eos] = True
        return ok

    def _tail(self, lm: FastLM, device: torch.device) -> Tensor:
        """LM ids of FAST ids 0..num_ids-1 (reverse order into the vocabulary tail)."""
        top = lm.vocab_size - 1 - lm.reserved_tail
        if top - (self.num_ids - 1) < 0:
            raise ContractError(
                f"LM vocabulary ({lm.vocab_size}, {lm.reserved_tail} reserved) is too small for "
                f"{self.num_ids} FAST ids"
            )
        return top - torch.arange(self.num_ids, device=device)

    def _lm(self, features: Features) -> FastLM | None:
        if not self.use_lm:
            return None
        if features.lm is None:
            raise ContractError(
                "this FAST head was built for a backbone with a language model, but Features.lm is None"
            )
        return features.lm

    def _lm_prefix(self, lm: FastLM, obs: Observation, ids: Tensor) -> Tensor:
        emb = lm.embed(ids)
        if self.lm_state is not None:
            s = self.lm_state(obs.state.to(self.lm_state.weight.dtype)).to(emb.dtype)
            emb = torch.cat([s.unsqueeze(1), emb], dim=1)
        return emb

    # -- training --------------------------------------------------------------------------------
    def loss(self, features: Features, obs: Observation, target: ActionTarget) -> HeadLoss:
        inp, tgt, metrics = self._teacher_forcing(target.actions)
        lm = self._lm(features)
        if lm is None:
            assert self.decoder is not None
            memory, mmask = self.decoder.memory(features, obs.state)
            logits, _ = self.decoder(inp, memory, mmask)
        else:
            tail = self._tail(lm, inp.device)
            logits, _ = lm.step(self._lm_prefix(lm, obs, tail[inp]), None)
            if self.lm_state is not None:
                logits = logits[:, 1:]
            if self.config.lm_full_vocab_loss:
                full_tgt = torch.where(tgt == IGNORE, tgt, tail[tgt.clamp_min(0)])
                loss = F.cross_entropy(logits.flatten(0, 1).float(), full_tgt.flatten(), ignore_index=IGNORE)
                logits = logits[..., tail]
                return HeadLoss(loss, {**metrics, "token_acc": _accuracy(logits, tgt)})
            logits = logits[..., tail]
        loss = F.cross_entropy(logits.flatten(0, 1).float(), tgt.flatten(), ignore_index=IGNORE)
        return HeadLoss(loss, {**metrics, "token_acc": _accuracy(logits, tgt)})

    # -- inference -------------------------------------------------------------------------------
    @torch.no_grad()
    def generate(self, features: Features, obs: Observation) -> list[list[int]]:
        """Greedy FAST ids per item (without the end token), using a KV cache throughout."""
        b, dev = features.batch_size, features.tokens.device
        allowed = self._allowed(dev)
        lm = self._lm(features)
        if lm is None:
            assert self.decoder is not None
            memory, mmask = self.decoder.memory(features, obs.state)
            logits, past = self.decoder(
                torch.full((b, 1), self.bos, dtype=torch.long, device=dev), memory, mmask
            )
        else:
            tail = self._tail(lm, dev)
            bos = torch.full((b, 1), int(tail[self.bos]), dtype=torch.long, device=dev)
            logits, past = lm.step(self._lm_prefix(lm, obs, bos), None)
            logits = logits[..., tail]
        done = torch.zeros(b, dtype=torch.bool, device=dev)
        out: list[Tensor] = []
        for step in range(self.max_tokens):
            nxt = logits[:, -1].float().masked_fill(~allowed, float("-inf")).argmax(-1)
            nxt = torch.where(done, torch.full_like(nxt, self.eos), nxt)
            out.append(nxt)
            done |= nxt == self.eos
            if bool(done.all()) or step == self.max_tokens - 1:
                break
            if lm is None:
                logits, past = self.decoder(nxt[:, None], memory, mmask, past)  # type: ignore[misc]
            else:
                logits, past = lm.step(lm.embed(tail[nxt][:, None]), past)
                logits = logits[..., tail]
        ids = torch.stack(out, dim=1).tolist()
        return [row[: row.index(self.eos)] if self.eos in row else row for row in ids]

    def sample(
        self,
        features: Features,
        obs: Observation,
        *,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        prefix_actions: Tensor | None = None,
        prefix_weights: Tensor | None = None,
    ) -> ActionChunk:
        """Greedy decode (deterministic: ``noise``/``generator``/prefixes are unused by a token head)."""
        seqs = self.generate(features, obs)
        acts_np, valid_np = self.tokenizer.decode(seqs)
        dtype = features.tokens.dtype if features.tokens.is_floating_point() else torch.float32
        acts = torch.as_tensor(acts_np, dtype=dtype, device=features.tokens.device)
        valid = torch.as_tensor(valid_np, device=features.tokens.device)
        acts = self._fallback(acts, valid)
        return ActionChunk(actions=acts, normalized=True, valid=valid)

    def _fallback(self, acts: Tensor, valid: Tensor) -> Tensor:
        """Invalid items get zeros or hold the last valid chunk's final action; valid ones update it."""
        b = acts.shape[0]
        if self._hold is None or self._hold.shape != (b, acts.shape[2]) or self._hold.device != acts.device:
            self._hold = torch.zeros(b, acts.shape[2], dtype=acts.dtype, device=acts.device)
        if self.config.fallback == "hold":
            held = self._hold.to(acts.dtype).unsqueeze(1).expand_as(acts)
            acts = torch.where(valid[:, None, None], acts, held)
        self._hold = torch.where(valid[:, None], acts[:, -1], self._hold)
        return acts

    def reset(self) -> None:
        """Forget the held action (new episode)."""
        self._hold = None


def _accuracy(logits: Tensor, tgt: Tensor) -> Tensor:
    keep = tgt != IGNORE
    hit = (logits.argmax(-1) == tgt) & keep
    return hit.sum().float() / keep.sum().clamp_min(1).float()
