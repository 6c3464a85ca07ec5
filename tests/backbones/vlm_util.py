"""Helpers for the transformers VLM backbone tests: tiny real architectures, saved like hub folders.

``save_tiny_pretrained`` writes what a downloaded checkpoint folder holds (config.json +
safetensors from ``save_pretrained``, a tokenizer, the model's own HF processor with its image
processor and chat template), from the backbone's ``tiny`` preset with a fixed seed. The tokenizer
is the backbone's byte-level stand-in saved as a ``PreTrainedTokenizerFast``; the processors are the
real transformers processor classes, so the reference outputs in the tests go through exactly the
code path a user of transformers would take.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from plug_vla.backbones.hf_vlm import CLIP_MEAN, CLIP_STD, HFVLMBackbone
from plug_vla.core.contracts import CameraSpec, Observation, Schema
from plug_vla.core.registry import BACKBONES

# tiny-preset camera sizes that keep each image a handful of tokens
IMAGE_SIZE = {"qwen3_vl": 16, "qwen2_5_vl": 16, "smolvlm": 32, "paligemma": 16}


def vlm_names() -> list[str]:
    """Every registered backbone built on transformers' VLM classes."""
    out = []
    for name in BACKBONES.names():
        cls = BACKBONES.get(name)
        if isinstance(cls, type) and issubclass(cls, HFVLMBackbone):
            out.append(name)
    return out


def schema(h: int = 24, w: int = 20) -> Schema:
    return Schema(
        cameras=(
            CameraSpec("front", "observation.images.front", (3, h, w)),
            CameraSpec("wrist", "observation.images.wrist", (3, h, w), optional=True),
        ),
        state_dim=4,
        action_dim=3,
    )


def observation(
    b: int = 2, h: int = 24, w: int = 20, seed: int = 0, wrist_mask: list[bool] | None = None
) -> Observation:
    g = torch.Generator().manual_seed(seed)
    imgs = {
        k: torch.randint(0, 256, (b, 3, h, w), dtype=torch.uint8, generator=g) for k in ("front", "wrist")
    }
    instructions = ("pick up the red cube", "open the top drawer, then close it")[:b]
    masks = {
        "front": torch.ones(b, dtype=torch.bool),
        "wrist": torch.tensor(wrist_mask if wrist_mask is not None else [True] * b),
    }
    return Observation(
        images=imgs, image_masks=masks, state=torch.zeros(b, 4), instruction=tuple(instructions)
    )


def tiny_hf_model(name: str, seed: int = 0) -> Any:
    cls = BACKBONES.get(name)
    config_class, model_class = cls.hf_classes(cls.model_types[0])
    torch.manual_seed(seed)
    model = model_class._from_config(
        config_class(**cls.preset_config("tiny")), attn_implementation="sdpa", dtype=torch.float32
    )
    return model.eval()


def tiny_processor(name: str, tokenizer: Any) -> Any:
    """The model's own transformers processor, configured for the tiny preset's image size."""
    import transformers as t

    from plug_vla.backbones.qwen_vl_common import QWEN2_VL_CHAT_TEMPLATE, QWEN3_VL_CHAT_TEMPLATE
    from plug_vla.backbones.smolvlm import SMOLVLM_CHAT_TEMPLATE

    s = IMAGE_SIZE[name]
    if name in ("qwen2_5_vl", "qwen3_vl"):
        mean, std = (CLIP_MEAN, CLIP_STD) if name == "qwen2_5_vl" else ((0.5,) * 3, (0.5,) * 3)
        geo = {"patch_size": 4, "merge_size": 2, "temporal_patch_size": 2}
        size = {"shortest_edge": 64, "longest_edge": 1 << 16}
        ip = t.Qwen2VLImageProcessor(image_mean=list(mean), image_std=list(std), size=size, **geo)
        if name == "qwen2_5_vl":
            vp = t.Qwen2VLVideoProcessor(image_mean=list(mean), image_std=list(std), size=size, **geo)
            return t.Qwen2_5_VLProcessor(ip, tokenizer, vp, chat_template=QWEN2_VL_CHAT_TEMPLATE)
        vp = t.Qwen3VLVideoProcessor(image_mean=list(mean), image_std=list(std), size=size, **geo)
        return t.Qwen3VLProcessor(ip, tokenizer, vp, chat_template=QWEN3_VL_CHAT_TEMPLATE)
    if name == "smolvlm":
        from transformers.models.smolvlm import processing_smolvlm

        if processing_smolvlm.num2words is None:
            # The processor insists on num2words (it spells out video durations); images never use it.
            processing_smolvlm.num2words = str
        ip = t.SmolVLMImageProcessor(
            do_image_splitting=False,
            size={"longest_edge": s},
            max_image_size={"longest_edge": s},
            image_mean=[0.5] * 3,
            image_std=[0.5] * 3,
        )
        return t.SmolVLMProcessor(
            ip, tokenizer, t.SmolVLMVideoProcessor(), image_seq_len=16, chat_template=SMOLVLM_CHAT_TEMPLATE
        )
    if name == "paligemma":
        ip = t.SiglipImageProcessor(size={"height": s, "width": s}, image_mean=[0.5] * 3, image_std=[0.5] * 3)
        ip.image_seq_length = (s // 4) ** 2
        return t.PaliGemmaProcessor(ip, tokenizer)
    raise KeyError(name)


def save_tiny_pretrained(name: str, folder: Path, seed: int = 0) -> tuple[Any, Any]:
    """Write a hub-layout folder for the tiny preset; returns (model, processor) as transformers loads them."""
    cls = BACKBONES.get(name)
    model = tiny_hf_model(name, seed)
    tokenizer = cls.make_standin_tokenizer(model.config)
    processor = tiny_processor(name, tokenizer)
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    return model, processor


def pil_images(obs: Observation, names: tuple[str, ...]) -> list[list[Any]]:
    """Per sample, the cameras as PIL images (what a transformers user hands the processor)."""
    from PIL import Image

    out = []
    for i in range(obs.batch_size):
        out.append(
            [Image.fromarray(np.ascontiguousarray(obs.images[n][i].permute(1, 2, 0).numpy())) for n in names]
        )
    return out


def reference_inputs(name: str, processor: Any, obs: Observation, names: tuple[str, ...]) -> dict[str, Any]:
    """The processor's inputs for ``obs`` (images already at the model's size: no resampling)."""
    images = pil_images(obs, names)
    if name == "paligemma":
        return dict(processor(text=list(obs.instruction), images=images, return_tensors="pt", padding=True))
    texts = []
    for instr in obs.instruction:
        content = [{"type": "image"} for _ in names] + [{"type": "text", "text": instr}]
        texts.append(
            processor.apply_chat_template(
                [{"role": "user", "content": content}], tokenize=False, add_generation_prompt=True
            )
        )
    kw: dict[str, Any] = {"return_tensors": "pt", "padding": True}
    if name in ("qwen2_5_vl", "qwen3_vl"):
        kw["return_mm_token_type_ids"] = True
        flat = [im for row in images for im in row]
        return dict(processor(text=texts, images=flat, **kw))
    return dict(processor(text=texts, images=images, **kw))
