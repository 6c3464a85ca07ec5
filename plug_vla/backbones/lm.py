"""The language-model handle a VLM backbone hands to token heads (FAST) through ``Features.lm``.

It implements the heads' ``FastLM`` protocol (plug_vla/heads/fast.py): ``vocab_size``,
``reserved_tail``, ``embed(ids)`` and ``step(embeds, cache)``. The handle is bound to one encoded
batch; ``step(embeds, None)`` runs after that batch's prefix. The prefix is a ``PrefixCache``: the
per-layer keys/values the backbone recorded while encoding, plus the prefix mask and the next
position id, so a step never re-runs the prefix, never mutates the cache it was given (transformers'
DynamicCache concatenates into new tensors) and keeps gradients flowing into the backbone.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

if TYPE_CHECKING:
    from plug_vla.backbones.hf_vlm import HFVLMBackbone
    from plug_vla.core.contracts import Observation


@dataclass(frozen=True)
class PrefixCache:
    """What the LM has already seen.

    kv: per LLM layer (keys, values), each (B, kv_heads, N, head_dim); keys after RoPE.
    mask: (B, N) bool, True where a cached token may be attended to (text padding and masked
    cameras are False). next_pos: (B,) long, the position id the next token gets.
    """

    kv: tuple[tuple[Tensor, Tensor], ...]
    mask: Tensor
    next_pos: Tensor

    @property
    def length(self) -> int:
        return int(self.mask.shape[1])


@contextlib.contextmanager
def _decode_mode(layers: nn.ModuleList) -> Iterator[None]:
    """Run the LLM layers causally and without checkpointing for one decode step.

    transformers drops the KV cache inside checkpointed layers (the step is short, so it runs
    without), and PaliGemma's Gemma marks its attention non-causal (its prefix is bidirectional),
    which SDPA/flash would apply to the new tokens too when no explicit mask is built.
    """
    saved = [
        (getattr(layer, "gradient_checkpointing", None), getattr(layer.self_attn, "is_causal", None))
        for layer in layers
    ]
    for layer in layers:
        if hasattr(layer, "gradient_checkpointing"):
            layer.gradient_checkpointing = False
        if hasattr(layer.self_attn, "is_causal"):
            layer.self_attn.is_causal = True
    try:
        yield
    finally:
        for layer, (ckpt, causal) in zip(layers, saved, strict=True):
            if ckpt is not None:
                layer.gradient_checkpointing = ckpt
            if causal is not None:
                layer.self_attn.is_causal = causal


class HFLanguageModel:
    """``FastLM`` over the decoder stack of an ``HFVLMBackbone``, bound to one encoded batch.

    A plain object (not an ``nn.Module``) so the backbone's parameters are registered once. When the
    batch was encoded without ``want_layer_kv`` there is no recorded prefix: the first
    ``step(..., None)`` then encodes the batch again with recording (correct, but a second prefix
    pass; heads that decode with the LM should ask for ``wants_layer_kv``).
    """

    _warned: bool = False

    def __init__(self, backbone: HFVLMBackbone, prefix: PrefixCache | None, obs: Observation | None) -> None:
        self._backbone = backbone
        self._prefix = prefix
        self._obs = obs

    @property
    def vocab_size(self) -> int:
        """Width of the LM's logits."""
        return int(self._backbone.lm_head.out_features)

    @property
    def reserved_tail(self) -> int:
        """Ids at the end of the logits FAST must not take: 128 special ids (openpi / lerobot) plus any
        embedding rows past the tokenizer (so PaliGemma's 257,216 rows map like openpi's 257,152)."""
        bb = self._backbone
        if bb.config.lm_reserved_tail is not None:
            return int(bb.config.lm_reserved_tail)
        return 128 + max(0, self.vocab_size - len(bb.tokenizer))

    @property
    def hidden_size(self) -> int:
        return int(self._backbone.feature_dim)

    @property
    def tokenizer(self) -> Any:
        return self._backbone.tokenizer

    @property
    def prefix(self) -> PrefixCache:
        if self._prefix is None:
            if self._obs is None:
                raise ValueError("this LM handle has no prefix")
            if not HFLanguageModel._warned:
                warnings.warn(
                    "a token head decoded with the backbone LM without asking for the prefix K/V "
                    "(wants_layer_kv): encoding the prefix a second time",
                    stacklevel=3,
                )
                HFLanguageModel._warned = True
            self._prefix = self._backbone.encode(self._obs, want_layer_kv=True).cache
        assert self._prefix is not None
        return self._prefix

    def embed(self, ids: Tensor) -> Tensor:
        return self._backbone.language_model.get_input_embeddings()(ids)

    def logits(self, hidden: Tensor) -> Tensor:
        """Final-normed hidden states -> vocabulary logits (the LM head)."""
        return self._backbone.lm_head(hidden)

    def step(
        self, embeds: Tensor, cache: PrefixCache | None, mask: Tensor | None = None
    ) -> tuple[Tensor, PrefixCache]:
        """Run (B, T, hidden) new embeddings causally after ``cache`` (None: after the prefix).

        Returns (B, T, vocab_size) logits and a new cache that also holds the new tokens; ``mask``
        (B, T) marks real new tokens (default all).
        """
        from transformers import DynamicCache

        bb = self._backbone
        lm = bb.language_model
        cache = self.prefix if cache is None else cache
        b, t = embeds.shape[:2]
        dev = embeds.device
        new_mask = (
            torch.ones(b, t, dtype=torch.bool, device=dev) if mask is None else mask.to(dev, torch.bool)
        )
        if len(cache.kv) != len(lm.layers):
            raise ValueError(f"prefix cache has {len(cache.kv)} layers, the LM has {len(lm.layers)}")
        past = DynamicCache()
        for i, (k, v) in enumerate(cache.kv):
            past.update(k, v, i)
        full_mask = torch.cat([cache.mask, new_mask], dim=1)
        pos = cache.next_pos[:, None] + torch.arange(t, device=dev)[None, :]
        with _decode_mode(lm.layers):
            out = lm(
                inputs_embeds=embeds.to(bb.dtype),
                attention_mask=full_mask,
                position_ids=bb.lm_position_ids(pos),
                past_key_values=past,
                use_cache=True,
            )
        logits = bb.lm_head(out.last_hidden_state)
        kv = tuple((layer.keys, layer.values) for layer in past.layers)
        return logits, PrefixCache(kv=kv, mask=full_mask, next_pos=cache.next_pos + t)
