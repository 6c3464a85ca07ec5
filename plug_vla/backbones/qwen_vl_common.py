"""What Qwen2.5-VL and Qwen3-VL share: torch patchification, M-RoPE position ids, the prompt.

Both take pixels as flattened patches ``(sum of t*h*w, C * temporal_patch * patch * patch)`` plus an
``image_grid_thw`` per image, and number vision tokens with 3-D (temporal, height, width) positions.
The processor does the patchification in numpy/PIL on the CPU; here it is the same reshape in torch
on the model's device, and the positions are computed without transformers' per-sample Python loop.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from plug_vla.backbones.hf_vlm import HFVLMBackbone, check_divisible, standin_tokenizer
from plug_vla.core.config import ConfigError


def patchify(pixels: Tensor, patch: int, merge: int, temporal: int) -> tuple[Tensor, Tensor]:
    """(n, C, H, W) normalized images -> (n * gh * gw, C * temporal * patch**2) patches and (n, 3) grid.

    The patch order is the Qwen2-VL image processor's: merge-size blocks of patches are contiguous,
    and a still image is repeated ``temporal`` times along time.
    """
    n, _, h, w = pixels.shape
    flat = patch_rows(pixels, patch, merge, temporal)
    grid = torch.tensor([1, h // patch, w // patch], dtype=torch.long, device=pixels.device)
    return flat, grid.expand(n, 3).contiguous()


def patch_rows(pixels: Tensor, patch: int, merge: int, temporal: int) -> Tensor:
    """The patch rows of ``patchify`` alone (no grid tensor: no host->device copy)."""
    n, c, h, w = pixels.shape
    gh, gw = h // patch, w // patch
    x = pixels.unsqueeze(1).expand(n, temporal, c, h, w)
    x = x.reshape(n, 1, temporal, c, gh // merge, merge, patch, gw // merge, merge, patch)
    x = x.permute(0, 1, 4, 7, 5, 8, 3, 2, 6, 9)
    return x.reshape(n * gh * gw, c * temporal * patch * patch)


def mrope_positions(ids: Tensor, valid: Tensor, image_token_id: int, grid_hw: tuple[int, int]) -> Tensor:
    """(3, B, N) M-RoPE position ids for prompts whose images all have the same token grid.

    Same numbers as ``get_rope_index``: text tokens advance all three axes by one; an image block
    starting at s gives its token (r, c) the positions (s, s + r, s + c), and the text after it
    continues at s + max(rows, cols). Padding gets 0.
    """
    rows, cols = grid_hw
    per_image = rows * cols
    is_img = (ids == image_token_id) & valid
    is_txt = valid & ~is_img
    img_incl = is_img.long().cumsum(1)
    img_excl = img_incl - is_img.long()
    txt_excl = is_txt.long().cumsum(1) - is_txt.long()
    base = txt_excl + (img_excl // per_image) * max(rows, cols)
    j = (img_incl - 1).clamp_min(0) % per_image
    zero = torch.zeros_like(base)
    pos = torch.stack(
        [base, base + torch.where(is_img, j // cols, zero), base + torch.where(is_img, j % cols, zero)], 0
    )
    return pos.masked_fill(~valid.unsqueeze(0), 0)


# Published chat template of Qwen2-VL / Qwen2.5-VL (chat_template.json of Qwen/Qwen2.5-VL-*-Instruct).
QWEN2_VL_CHAT_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}"
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n"
    "{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}{% if add_vision_id %}Picture {{ image_count.value }}: "
    "{% endif %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}{% set video_count.value = video_count.value + 1 %}"
    "{% if add_vision_id %}Video {{ video_count.value }}: {% endif %}<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n{% endif %}{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)

# Qwen3-VL's published template (chat_template.json of Qwen/Qwen3-VL-8B-Instruct) reduced to what a
# robot prompt uses; for user turns of images and text it renders the same string (no default system
# turn, unlike Qwen2.5-VL).
QWEN3_VL_CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}{% endif %}<|im_end|>\n"
    "{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


class QwenVLBackbone(HFVLMBackbone):
    """Qwen-VL family: ``vlm.model.visual`` (ViT + patch merger) and ``vlm.model.language_model``."""

    image_placeholder: ClassVar[str] = "<|vision_start|><|image_pad|><|vision_end|>"
    default_grid: ClassVar[int] = 8  # merged tokens per side by default: 64 tokens per camera

    @property
    def language_model(self) -> nn.Module:
        return self.vlm.model.language_model

    def parameter_parts(self) -> dict[str, str]:
        """Label -> parameter-name prefix, for ``plug-vla show policy`` (plug_vla.compose.params)."""
        return {
            "vision": "vlm.model.visual.",
            "language": "vlm.model.language_model.",
            "lm_head": "vlm.lm_head.",
        }

    def _setup_geometry(self) -> None:
        vc = self.vlm.config.vision_config
        self.patch_size = int(vc.patch_size)
        self.merge_size = int(vc.spatial_merge_size)
        self.temporal_patch_size = int(vc.temporal_patch_size)
        pre = self.image_processor_config
        for key, want in (("patch_size", self.patch_size), ("merge_size", self.merge_size)):
            if key in pre and int(pre[key]) != want:
                raise ConfigError(
                    f"preprocessor_config.json {key}={pre[key]} but the vision config says {want}"
                )
        cell = self.patch_size * self.merge_size  # pixels per merged token
        size = self._requested_size((self.default_grid * cell, self.default_grid * cell))
        check_divisible(self.family, size, cell)
        self.image_size = size
        self.grid = (size[0] // cell, size[1] // cell)
        self.tokens_per_camera = self.grid[0] * self.grid[1]

    def image_block(self) -> str:
        return "<|vision_start|>" + "<|image_pad|>" * self.tokens_per_camera + "<|vision_end|>"

    def _special_token_ids(self) -> dict[str, int]:
        c = self.vlm.config
        return {
            "<|image_pad|>": int(c.image_token_id),
            "<|vision_start|>": int(c.vision_start_token_id),
            "<|vision_end|>": int(c.vision_end_token_id),
        }

    @classmethod
    def make_standin_tokenizer(cls, hf_cfg: Any) -> Any:
        text = hf_cfg.get_text_config()
        bos = getattr(text, "bos_token_id", None) or getattr(hf_cfg, "bos_token_id", None)
        eos = getattr(text, "eos_token_id", None) or getattr(hf_cfg, "eos_token_id", None)
        specials = {
            "<|endoftext|>": bos,
            "<|im_start|>": None,
            "<|im_end|>": eos,
            "<|vision_start|>": hf_cfg.vision_start_token_id,
            "<|vision_end|>": hf_cfg.vision_end_token_id,
            "<|image_pad|>": hf_cfg.image_token_id,
            "<|video_pad|>": hf_cfg.video_token_id,
        }
        return standin_tokenizer(
            specials,
            vocab_size=int(text.vocab_size),
            bos=None,
            eos="<|im_end|>",
            pad="<|endoftext|>",
            chat_template=cls.fallback_chat_template,
        )

    def position_ids(self, ids: Tensor, valid: Tensor, mask: Tensor) -> Tensor:
        return mrope_positions(ids, valid, self.image_token_id, self.grid)

    def lm_position_ids(self, pos: Tensor) -> Tensor:
        return pos.unsqueeze(0).expand(3, *pos.shape)

    def forward_prefix(
        self,
        ids: Tensor,
        attention_mask: Tensor,
        position_ids: Tensor,
        pixels: Tensor,
        hidden_states: bool,
        cache: Any = None,
    ) -> Any:
        b, n_cam = pixels.shape[:2]
        flat, grid = patchify(
            pixels.flatten(0, 1), self.patch_size, self.merge_size, self.temporal_patch_size
        )  # images ordered (sample, camera), as the image tokens appear
        return self.vlm.model(
            input_ids=ids,
            attention_mask=attention_mask,
            position_ids=position_ids,
            pixel_values=flat,
            image_grid_thw=grid,
            past_key_values=cache,
            use_cache=cache is not None,
            output_hidden_states=hidden_states,
        )
