"""PaliGemma backbone (transformers' ``PaliGemmaForConditionalGeneration``): SigLIP + Gemma, as in pi0.

The prefix is PaliGemma's (and openpi pi0's): every camera's 256 image tokens first (224 px, 14 px
patches), then ``<bos>`` + the instruction + a newline, with full (bidirectional) attention over the
whole prefix; positions count from 1 as transformers' PaliGemma does. Images are padded to 224 px
keeping the aspect ratio (openpi's ``resize_with_pad``) and normalized to [-1, 1].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from plug_vla.backbones.hf_vlm import (
    HFVLMBackbone,
    VLMConfig,
    check_divisible,
    preset_param_counts_for,
    standin_tokenizer,
)
from plug_vla.core.config import ConfigError

PRESETS: dict[str, dict[str, Any]] = {
    # Tiny random-init architecture for tests: 2 LLM layers, hidden 64, 16 px images -> 16 tokens.
    "tiny": {
        "image_token_index": 260,
        "projection_dim": 64,
        "hidden_size": 64,
        "vocab_size": 272,
        "text_config": {
            "model_type": "gemma",
            "vocab_size": 272,
            "hidden_size": 64,
            "intermediate_size": 128,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 1,
            "head_dim": 16,
            "max_position_embeddings": 1024,
            "bos_token_id": 2,
            "eos_token_id": 1,
            "pad_token_id": 0,
        },
        "vision_config": {
            "model_type": "siglip_vision_model",
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "image_size": 16,
            "patch_size": 4,
            "projection_dim": 64,
            "vision_use_head": False,
        },
    },
    # huggingface.co/google/paligemma-3b-pt-224/blob/main/config.json (the pi0 / openpi base VLM)
    "paligemma-3b-pt-224": {
        "bos_token_id": 2,
        "eos_token_id": 1,
        "pad_token_id": 0,
        "hidden_size": 2048,
        "image_token_index": 257152,
        "projection_dim": 2048,
        "text_config": {
            "model_type": "gemma",
            "hidden_size": 2048,
            "intermediate_size": 16384,
            "num_attention_heads": 8,
            "num_hidden_layers": 18,
            "num_key_value_heads": 1,
            "vocab_size": 257216,
            "bos_token_id": 2,
            "eos_token_id": 1,
            "pad_token_id": 0,
        },
        "vision_config": {
            "model_type": "siglip_vision_model",
            "hidden_size": 1152,
            "intermediate_size": 4304,
            "num_attention_heads": 16,
            "num_hidden_layers": 27,
            "patch_size": 14,
            "projection_dim": 2048,
            "projector_hidden_act": "gelu_fast",
            "vision_use_head": False,
        },
    },
}

PUBLISHED: dict[str, tuple[int, str]] = {
    # keras-hub's pali_gemma_3b_224 preset lists 2,923,335,408: the same weights without the 64
    # padding rows of the 257,216-row embedding (vocabulary 257,152).
    "paligemma-3b-pt-224": (
        2_923_466_480,
        "google/paligemma-3b-pt-224 loaded with transformers (PaliGemmaForConditionalGeneration, "
        "2,923,466,480 params); keras-hub pali_gemma_3b_224 metadata: 2,923,335,408",
    ),
}


@dataclass
class PaliGemmaBackboneConfig(VLMConfig):
    """PaliGemma's options: the fields every transformers VLM backbone shares (``VLMConfig``)."""


class PaliGemmaBackbone(HFVLMBackbone):
    """PaliGemma prefix encoder; see the module docstring."""

    Config: ClassVar[type] = PaliGemmaBackboneConfig
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = PRESETS
    PUBLISHED: ClassVar[dict[str, tuple[int, str]]] = PUBLISHED
    family: ClassVar[str] = "PaliGemma"
    model_types: ClassVar[tuple[str, ...]] = ("paligemma",)
    default_resize: ClassVar[str] = "pad"
    interpolation: ClassVar[str] = "bicubic"
    image_placeholder: ClassVar[str] = "<image>"
    add_special_tokens: ClassVar[bool] = False  # the prompt string carries <bos>, as the processor's
    first_position: ClassVar[int] = 1

    @classmethod
    def hf_classes(cls, model_type: str) -> tuple[type, type]:
        from transformers import PaliGemmaConfig, PaliGemmaForConditionalGeneration

        return PaliGemmaConfig, PaliGemmaForConditionalGeneration

    @property
    def language_model(self) -> nn.Module:
        return self.vlm.model.language_model

    def _setup_geometry(self) -> None:
        vc = self.vlm.config.vision_config
        native = (int(vc.image_size), int(vc.image_size))
        size = self._requested_size(native)
        if size != native:
            raise ConfigError(
                f"backbone.image_size: this SigLIP tower takes {native[0]} px images, got {size}"
            )
        check_divisible(self.family, size, int(vc.patch_size))
        self.image_size = size
        self.tokens_per_camera = (size[0] // int(vc.patch_size)) * (size[1] // int(vc.patch_size))

    def image_block(self) -> str:
        return "<image>" * self.tokens_per_camera

    def _special_token_ids(self) -> dict[str, int]:
        return {"<image>": self.image_token_id}

    @classmethod
    def make_standin_tokenizer(cls, hf_cfg: Any) -> Any:
        text = hf_cfg.get_text_config()
        specials = {
            "<pad>": getattr(text, "pad_token_id", None),
            "<eos>": getattr(text, "eos_token_id", None),
            "<bos>": getattr(text, "bos_token_id", None),
            "<image>": hf_cfg.image_token_id,
        }
        return standin_tokenizer(
            specials, vocab_size=int(text.vocab_size), bos="<bos>", eos="<eos>", pad="<pad>"
        )

    def render_prompt(self, instruction: str, *, expand: bool = True) -> str:
        """PaliGemma's ``build_string_from_input``: image tokens, <bos>, the prompt, a newline."""
        n = len(self.schema.cameras)
        images = (self.image_block() if expand else self.image_placeholder) * n
        if self.config.prompt is not None:
            return self.config.prompt.format(images=images, instruction=instruction)
        return f"{images}{self.tokenizer.bos_token}{instruction}\n"

    @property
    def causal_prefix(self) -> bool:
        return False  # PaliGemma's prefix is bidirectional (token_type_ids 0)

    def forward_prefix(
        self,
        ids: Tensor,
        attention_mask: Tensor,
        position_ids: Tensor,
        pixels: Tensor,
        hidden_states: bool,
        cache: Any = None,
    ) -> Any:
        return self.vlm.model(
            input_ids=ids,
            pixel_values=pixels.flatten(0, 1),  # (B * cams, 3, H, W), ordered as the image tokens
            attention_mask=attention_mask,
            position_ids=position_ids,
            token_type_ids=torch.zeros_like(ids),  # all prefix: bidirectional attention
            past_key_values=cache,
            use_cache=cache is not None,
            output_hidden_states=hidden_states,
        )


def preset_param_counts() -> dict[str, tuple[int, int, str]]:
    """Full-size presets built on the meta device: name -> (built, published, source)."""
    return preset_param_counts_for(PaliGemmaBackbone)
