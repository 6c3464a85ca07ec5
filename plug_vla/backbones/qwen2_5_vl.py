"""Qwen2.5-VL backbone (transformers' ``Qwen2_5_VLForConditionalGeneration``).

The VLM of StarVLA's Qwen-based policies and of many OpenVLA-style recipes. Images: 14 px patches
merged 2x2 (a 28 px cell per token), so a 224 px camera gives 8 x 8 = 64 tokens; CLIP
normalization; window attention in the ViT with full attention every eighth block.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from plug_vla.backbones.hf_vlm import CLIP_MEAN, CLIP_STD, VLMConfig, preset_param_counts_for
from plug_vla.backbones.qwen_vl_common import QWEN2_VL_CHAT_TEMPLATE, QwenVLBackbone


def _published(
    hidden: int, intermediate: int, layers: int, heads: int, kv_heads: int, vocab: int, tie: bool
) -> dict[str, Any]:
    """The published Qwen2.5-VL config.json layout; the sizes are what differs between 3B and 7B."""
    return {
        "bos_token_id": 151643,
        "eos_token_id": 151645,
        "image_token_id": 151655,
        "video_token_id": 151656,
        "vision_start_token_id": 151652,
        "vision_end_token_id": 151653,
        "vision_token_id": 151654,
        "tie_word_embeddings": tie,
        "text_config": {
            "attention_dropout": 0.0,
            "bos_token_id": 151643,
            "eos_token_id": 151645,
            "hidden_act": "silu",
            "hidden_size": hidden,
            "initializer_range": 0.02,
            "intermediate_size": intermediate,
            "max_position_embeddings": 128000,
            "max_window_layers": 70 if hidden == 2048 else 28,
            "num_attention_heads": heads,
            "num_hidden_layers": layers,
            "num_key_value_heads": kv_heads,
            "rms_norm_eps": 1e-6,
            "rope_scaling": {"mrope_section": [16, 24, 24], "rope_type": "default", "type": "default"},
            "rope_theta": 1000000.0,
            "sliding_window": 32768,
            "tie_word_embeddings": tie,
            "use_sliding_window": False,
            "vocab_size": vocab,
        },
        "vision_config": {
            "depth": 32,
            "fullatt_block_indexes": [7, 15, 23, 31],
            "hidden_act": "silu",
            "hidden_size": 1280,
            "in_channels": 3,
            "in_chans": 3,
            "initializer_range": 0.02,
            "intermediate_size": 3420,
            "num_heads": 16,
            "out_hidden_size": hidden,
            "patch_size": 14,
            "spatial_merge_size": 2,
            "spatial_patch_size": 14,
            "temporal_patch_size": 2,
            "tokens_per_second": 2,
            "window_size": 112,
        },
    }


PRESETS: dict[str, dict[str, Any]] = {
    # Tiny random-init architecture for tests: 2 LLM layers, hidden 64, 8 px token cells.
    "tiny": {
        "bos_token_id": 256,
        "eos_token_id": 258,
        "image_token_id": 262,
        "video_token_id": 263,
        "vision_start_token_id": 259,
        "vision_end_token_id": 260,
        "vision_token_id": 261,
        "tie_word_embeddings": True,
        "text_config": {
            "vocab_size": 272,
            "hidden_size": 64,
            "intermediate_size": 128,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "max_position_embeddings": 1024,
            "rope_theta": 10000.0,
            "rope_scaling": {"mrope_section": [2, 3, 3], "rope_type": "default", "type": "default"},
            "tie_word_embeddings": True,
            "bos_token_id": 256,
            "eos_token_id": 258,
        },
        "vision_config": {
            "depth": 2,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_heads": 2,
            "patch_size": 4,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "out_hidden_size": 64,
            "window_size": 16,
            "fullatt_block_indexes": [1],
            "hidden_act": "silu",
        },
    },
    # huggingface.co/Qwen/Qwen2.5-VL-3B-Instruct/blob/main/config.json
    "qwen2.5-vl-3b-instruct": _published(2048, 11008, 36, 16, 2, 151936, tie=True),
    # huggingface.co/Qwen/Qwen2.5-VL-7B-Instruct/blob/main/config.json
    "qwen2.5-vl-7b-instruct": _published(3584, 18944, 28, 28, 4, 152064, tie=False),
}

PUBLISHED: dict[str, tuple[int, str]] = {
    "qwen2.5-vl-3b-instruct": (
        3_754_622_976,
        "huggingface.co/api/models/Qwen/Qwen2.5-VL-3B-Instruct safetensors.total (BF16)",
    ),
    "qwen2.5-vl-7b-instruct": (
        8_292_166_656,
        "huggingface.co/api/models/Qwen/Qwen2.5-VL-7B-Instruct numParameters / safetensors.total (BF16)",
    ),
}


@dataclass
class Qwen2_5_VLBackboneConfig(VLMConfig):  # noqa: N801 - transformers' spelling of the family
    """Qwen2.5-VL's options: the fields every transformers VLM backbone shares (``VLMConfig``)."""


class Qwen2_5_VLBackbone(QwenVLBackbone):  # noqa: N801 - transformers' spelling of the family
    """Qwen2.5-VL prefix encoder; see the module docstring."""

    Config: ClassVar[type] = Qwen2_5_VLBackboneConfig
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = PRESETS
    PUBLISHED: ClassVar[dict[str, tuple[int, str]]] = PUBLISHED
    family: ClassVar[str] = "Qwen2.5-VL"
    model_types: ClassVar[tuple[str, ...]] = ("qwen2_5_vl",)
    fallback_chat_template: ClassVar[str | None] = QWEN2_VL_CHAT_TEMPLATE
    default_mean: ClassVar[tuple[float, float, float]] = CLIP_MEAN
    default_std: ClassVar[tuple[float, float, float]] = CLIP_STD

    @classmethod
    def hf_classes(cls, model_type: str) -> tuple[type, type]:
        from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

        return Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration


def preset_param_counts() -> dict[str, tuple[int, int, str]]:
    """Full-size presets built on the meta device: name -> (built, published, source)."""
    return preset_param_counts_for(Qwen2_5_VLBackbone)
