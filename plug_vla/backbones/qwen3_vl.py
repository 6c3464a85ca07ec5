"""Qwen3-VL backbone (transformers' ``Qwen3VLForConditionalGeneration``).

Embodied-R1.5 (8B, from Qwen3-VL-8B-Instruct) and GR00T N1.7-style policies use this architecture;
GR00T reads LLM layer 12 and drops the layers above (``layers: 12``). DeepStack features from the
vision tower are added to the first LLM layers' image positions by transformers' own forward.
Images: 16 px patches merged 2x2, so a 256 px camera gives 8 x 8 = 64 tokens (256 px is also the
published processor's minimum, ``shortest_edge`` 65536 pixels); CLIP-style normalization with mean
and std 0.5.

In-prompt action tokens (``action_tokens: H``, StarVLA's QwenOFT): the instruction gets the suffix
`` Please predict the next H robot actions: <action>`` + H x "🔍" + ``<action>.``, optionally inside
StarVLA's CoT template (``instruction_template``), the batch is padded on the LEFT, and the final
hidden states (after the last norm) at the LAST H positions whose id is the placeholder's first
token id go to the head as ``Features.extras["action_queries"]`` (B, H, D). StarVLA's image path is
``host_resize`` (PIL bicubic on the host, its ``obs_image_size``, 224 px) and then the processor's
own resize (``resize: processor``: smart_resize lifts 224 to 256 px: 64 tokens per camera).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
import torch
from torch import Tensor, nn

from plug_vla.backbones.hf_vlm import _KV_RECORD, VLMConfig, preset_param_counts_for
from plug_vla.backbones.lm import HFLanguageModel, PrefixCache
from plug_vla.backbones.qwen_vl_common import QWEN3_VL_CHAT_TEMPLATE, QwenVLBackbone, patch_rows
from plug_vla.core.config import ConfigError
from plug_vla.core.contracts import ContractError, Features, Observation

# Architecture values from the published config.json files; parameter counts from the published
# safetensors metadata (huggingface.co/api/models/<id>: safetensors.total), which the meta-device
# build reproduces exactly.
PRESETS: dict[str, dict[str, Any]] = {
    # Tiny random-init architecture for tests: 2 LLM layers, hidden 64, 8 px token cells.
    "tiny": {
        "image_token_id": 262,
        "video_token_id": 263,
        "vision_start_token_id": 259,
        "vision_end_token_id": 260,
        "tie_word_embeddings": False,
        "text_config": {
            "vocab_size": 272,
            "hidden_size": 64,
            "intermediate_size": 128,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "head_dim": 16,
            "max_position_embeddings": 1024,
            "rope_theta": 10000.0,
            "rope_scaling": {"rope_type": "default", "mrope_section": [4, 2, 2], "mrope_interleaved": True},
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
            "num_position_embeddings": 16,
            "deepstack_visual_indexes": [0],
        },
    },
    # huggingface.co/Qwen/Qwen3-VL-8B-Instruct/blob/main/config.json (revision 0c351dd)
    "qwen3-vl-8b-instruct": {
        "image_token_id": 151655,
        "video_token_id": 151656,
        "vision_start_token_id": 151652,
        "vision_end_token_id": 151653,
        "tie_word_embeddings": False,
        "text_config": {
            "attention_bias": False,
            "attention_dropout": 0.0,
            "bos_token_id": 151643,
            "eos_token_id": 151645,
            "head_dim": 128,
            "hidden_act": "silu",
            "hidden_size": 4096,
            "initializer_range": 0.02,
            "intermediate_size": 12288,
            "max_position_embeddings": 262144,
            "num_attention_heads": 32,
            "num_hidden_layers": 36,
            "num_key_value_heads": 8,
            "rms_norm_eps": 1e-6,
            "rope_scaling": {
                "mrope_interleaved": True,
                "mrope_section": [24, 20, 20],
                "rope_type": "default",
            },
            "rope_theta": 5000000,
            "vocab_size": 151936,
        },
        "vision_config": {
            "deepstack_visual_indexes": [8, 16, 24],
            "depth": 27,
            "hidden_act": "gelu_pytorch_tanh",
            "hidden_size": 1152,
            "in_channels": 3,
            "initializer_range": 0.02,
            "intermediate_size": 4304,
            "num_heads": 16,
            "num_position_embeddings": 2304,
            "out_hidden_size": 4096,
            "patch_size": 16,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
        },
    },
    # huggingface.co/Qwen/Qwen3-VL-2B-Instruct/blob/main/config.json (revision 8964489)
    "qwen3-vl-2b-instruct": {
        "image_token_id": 151655,
        "video_token_id": 151656,
        "vision_start_token_id": 151652,
        "vision_end_token_id": 151653,
        "tie_word_embeddings": True,
        "text_config": {
            "attention_bias": False,
            "attention_dropout": 0.0,
            "bos_token_id": 151643,
            "eos_token_id": 151645,
            "head_dim": 128,
            "hidden_act": "silu",
            "hidden_size": 2048,
            "initializer_range": 0.02,
            "intermediate_size": 6144,
            "max_position_embeddings": 262144,
            "num_attention_heads": 16,
            "num_hidden_layers": 28,
            "num_key_value_heads": 8,
            "rms_norm_eps": 1e-6,
            "rope_scaling": {
                "mrope_interleaved": True,
                "mrope_section": [24, 20, 20],
                "rope_type": "default",
            },
            "rope_theta": 5000000,
            "tie_word_embeddings": True,
            "vocab_size": 151936,
        },
        "vision_config": {
            "deepstack_visual_indexes": [5, 11, 17],
            "depth": 24,
            "hidden_act": "gelu_pytorch_tanh",
            "hidden_size": 1024,
            "in_channels": 3,
            "initializer_range": 0.02,
            "intermediate_size": 4096,
            "num_heads": 16,
            "num_position_embeddings": 2304,
            "out_hidden_size": 2048,
            "patch_size": 16,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
        },
    },
}

PUBLISHED: dict[str, tuple[int, str]] = {
    "qwen3-vl-8b-instruct": (
        8_767_123_696,
        "huggingface.co/api/models/Qwen/Qwen3-VL-8B-Instruct safetensors.total (BF16), revision 0c351dd",
    ),
    "qwen3-vl-2b-instruct": (
        2_127_532_032,
        "huggingface.co/api/models/Qwen/Qwen3-VL-2B-Instruct safetensors.total (BF16)",
    ),
}


STARVLA_ACTION_TOKEN = "🔍"
STARVLA_ACTION_SUFFIX = " Please predict the next {n} robot actions: <action>{tokens}<action>."


@dataclass
class Qwen3VLBackboneConfig(VLMConfig):
    """``VLMConfig`` plus StarVLA's in-prompt action tokens and its host-side image resize.

    ``action_tokens`` > 0 turns the mode on (QwenOFT: the action horizon, 8 for LIBERO).
    ``instruction_template``: StarVLA's ``datasets.vla_data.CoT_prompt``; its ``{instruction}`` is
    replaced by the instruction WITH the action suffix, as StarVLA does.
    ``host_resize``: (H, W) every camera is resized to on the host with PIL bicubic before the
    backbone's own resize (StarVLA's dataloader and ``obs_image_size``: 224 x 224).
    """

    action_tokens: int = 0
    action_token: str = STARVLA_ACTION_TOKEN
    action_suffix: str = STARVLA_ACTION_SUFFIX
    instruction_template: str | None = None
    padding: Literal["right", "left"] = "right"
    host_resize: list[int] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.action_tokens < 0:
            raise ValueError(f"action_tokens must be >= 0, got {self.action_tokens}")
        if self.action_tokens and "{tokens}" not in self.action_suffix:
            raise ValueError("action_suffix must contain {tokens} (where the placeholders go)")
        if self.instruction_template is not None and "{instruction}" not in self.instruction_template:
            raise ValueError("instruction_template must contain {instruction}")
        if self.host_resize is not None:
            hr = self.host_resize
            self.host_resize = [int(hr), int(hr)] if isinstance(hr, int) else [int(v) for v in hr]
            if len(self.host_resize) != 2:
                raise ValueError(f"host_resize must be [H, W], got {hr}")


def pil_resize(img: Tensor, size: tuple[int, int]) -> Tensor:
    """(B, 3, H, W) uint8 -> (B, 3, h, w) uint8 through PIL's bicubic resize, image by image (what
    StarVLA's ``Image.resize`` does; PIL returns a copy when the size already matches)."""
    from PIL import Image

    if tuple(img.shape[-2:]) == tuple(size):
        return img
    out = []
    for x in img.detach().cpu().permute(0, 2, 3, 1).numpy():
        r = Image.fromarray(np.ascontiguousarray(x)).resize((size[1], size[0]), Image.BICUBIC)
        out.append(torch.from_numpy(np.asarray(r).copy()))
    return torch.stack(out).permute(0, 3, 1, 2).contiguous().to(img.device)


@dataclass
class StaticPrefix:
    """What one static-shape prefix needs besides the pixels: every tensor here depends only on the
    instructions, the camera geometry and (``vision_pos``) the vision tower's position table."""

    ids: Tensor  # (B, N) token ids
    valid: Tensor  # (B, N) text validity (= the token mask: no camera can be masked)
    pos: Tensor  # (3, B, N) M-RoPE positions
    image_index: Tensor  # (n_image_tokens,) flat indices into B * N of the image tokens, in order
    rope: tuple[Tensor, Tensor]  # the LLM's (cos, sin) for ``pos``
    attn_mask: Any  # transformers' create_causal_mask result (None: causal SDPA without a mask)
    vision_rope: tuple[Tensor, Tensor]  # the vision tower's (cos, sin) per patch
    vision_pos: Tensor  # (patches, hidden) interpolated position embeddings
    vision_pos_key: tuple[int, int]  # (data_ptr, _version) of pos_embed.weight they came from


def vision_block(block: nn.Module, x: Tensor, rope: tuple[Tensor, Tensor], n_images: int) -> Tensor:
    """One ``Qwen3VLVisionBlock`` on ``n_images`` images of the same patch count, with one batched
    attention call (images as the batch) instead of transformers' per-image split, which reads the
    lengths back to the host (``tolist``) in every block. Same arithmetic as the block's forward,
    through the same attention function (``sdpa_attention_forward`` for SDPA)."""
    from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS
    from transformers.models.qwen3_vl.modeling_qwen3_vl import (
        apply_rotary_pos_emb_vision,
        eager_attention_forward,
    )

    attn = block.attn
    s = x.shape[0]
    h = block.norm1(x)
    q, k, v = attn.qkv(h).reshape(s, 3, attn.num_heads, -1).permute(1, 0, 2, 3).unbind(0)
    q, k = apply_rotary_pos_emb_vision(q, k, *rope)
    q, k, v = (t.reshape(n_images, s // n_images, attn.num_heads, -1).transpose(1, 2) for t in (q, k, v))
    fn = ALL_ATTENTION_FUNCTIONS.get_interface(attn.config._attn_implementation, eager_attention_forward)
    o, _ = fn(attn, q, k, v, attention_mask=None, scaling=attn.scaling, dropout=0.0, is_causal=False)
    x = x + attn.proj(o.reshape(s, -1).contiguous())  # o: (n_images, L, heads, head_dim)
    return x + block.mlp(block.norm2(x))


class Qwen3VLBackbone(QwenVLBackbone):
    """Qwen3-VL prefix encoder; see the module docstring.

    ``static_prefix = True`` (inference) routes ``encode`` through ``encode_static`` where it applies:
    the same numbers as transformers' forward, with everything that depends only on the
    instruction and the image geometry cached, and the vision tower and LLM prefix free of host
    syncs and host->device copies (``vision_static`` / ``lm_static`` can be captured as CUDA graphs).
    """

    static_prefix: bool = False
    Config: ClassVar[type] = Qwen3VLBackboneConfig

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = PRESETS
    PUBLISHED: ClassVar[dict[str, tuple[int, str]]] = PUBLISHED
    family: ClassVar[str] = "Qwen3-VL"
    model_types: ClassVar[tuple[str, ...]] = ("qwen3_vl",)
    fallback_chat_template: ClassVar[str | None] = QWEN3_VL_CHAT_TEMPLATE
    default_mean: ClassVar[tuple[float, float, float]] = (0.5, 0.5, 0.5)
    default_std: ClassVar[tuple[float, float, float]] = (0.5, 0.5, 0.5)

    def __init__(self, config: Qwen3VLBackboneConfig, schema: Any, assets: Any = None) -> None:
        self.padding_side = getattr(config, "padding", "right")
        super().__init__(config, schema, assets)
        self.action_token_id: int | None = None
        if getattr(config, "action_tokens", 0):
            ids = list(self.tokenizer(config.action_token, add_special_tokens=False)["input_ids"])
            if not ids:
                raise ConfigError(
                    f"backbone.action_token {config.action_token!r}: the tokenizer "
                    f"({self._tokenizer_dir or 'stand-in'}) encodes it to no token"
                )
            self.action_token_id = int(ids[0])  # StarVLA: the first id of the placeholder's encoding

    @classmethod
    def hf_classes(cls, model_type: str) -> tuple[type, type]:
        from transformers import Qwen3VLConfig as HFQwen3VLConfig
        from transformers import Qwen3VLForConditionalGeneration

        return HFQwen3VLConfig, Qwen3VLForConditionalGeneration

    # -- StarVLA in-prompt action tokens ----------------------------------------------------------
    def action_prompt(self, instruction: str) -> str:
        """The text StarVLA's QwenOFT puts in the user turn for one instruction."""
        c = self.config
        n = int(getattr(c, "action_tokens", 0))
        if not n:
            return instruction
        text = instruction + c.action_suffix.format(n=n, tokens=c.action_token * n)
        if c.instruction_template is not None:
            text = c.instruction_template.replace("{instruction}", text)
        return text

    def token_ids(self, instruction: str) -> list[int]:
        return super().token_ids(self.action_prompt(instruction))

    def gather_action_queries(self, ids: Tensor, valid: Tensor, hidden: Tensor) -> Tensor:
        """(B, H, D) hidden states at the LAST H valid positions holding the placeholder id, in order."""
        n = int(self.config.action_tokens)
        hit = (ids == self.action_token_id) & valid
        counts = hit.sum(1)
        if bool((counts < n).any()):
            raise ContractError(
                f"backbone: the prompt holds {counts.tolist()} action placeholders "
                f"({self.config.action_token!r}, id {self.action_token_id}) per sample, need {n}"
            )
        idx = torch.arange(ids.shape[1], device=ids.device).expand_as(ids)
        pos = torch.where(hit, idx, torch.full_like(idx, -1)).topk(n, dim=1).values.sort(dim=1).values
        return hidden.gather(1, pos.unsqueeze(-1).expand(-1, -1, hidden.shape[-1]))

    def resize_camera(self, img: Tensor, size: tuple[int, int]) -> Tensor:
        hr = getattr(self.config, "host_resize", None)
        if hr is not None:
            img = pil_resize(img, (int(hr[0]), int(hr[1])))
        if self.resize_mode == "processor":
            self._check_processor_size(tuple(img.shape[-2:]), size)
        return super().resize_camera(img, size)

    def _check_processor_size(self, got: tuple[int, ...], size: tuple[int, int]) -> None:
        """``resize: processor`` resizes to the processor's smart_resize of the input: it must be
        the size the token count was laid out for."""
        from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize

        pre = self.image_processor_config
        sz = pre.get("size") or {}
        lo = int(pre.get("min_pixels") or sz.get("shortest_edge") or 65536)
        hi = int(pre.get("max_pixels") or sz.get("longest_edge") or 16777216)
        want = smart_resize(int(got[0]), int(got[1]), self.patch_size * self.merge_size, lo, hi)
        if tuple(want) != tuple(size):
            raise ContractError(
                f"backbone: the processor would resize {tuple(got)} images to {tuple(want)} but "
                f"image_size is {tuple(size)}; set backbone.image_size: {list(want)}"
            )

    # -- static-shape inference path ----------------------------------------------------------
    def static_applies(self) -> bool:
        """Whether ``encode_static`` gives exactly ``encode``'s result: no camera can be masked (the
        token mask is then the text validity), no hidden states exposed, no grad, SDPA everywhere."""
        vis_impl = self.vlm.model.visual.config._attn_implementation
        return (
            not torch.is_grad_enabled()
            and not self._expose
            and not self.config.allow_missing_cameras
            and not any(c.optional for c in self.schema.cameras)
            and self.config.attn_implementation == "sdpa"
            and vis_impl == "sdpa"
        )

    def static_inputs(self, instructions: tuple[str, ...]) -> StaticPrefix:
        """The cached ``StaticPrefix`` of a batch of instructions (built on the first call)."""
        cache: dict[tuple[str, ...], StaticPrefix] = self.__dict__.setdefault("_static_cache", {})
        vis = self.vlm.model.visual
        w = vis.pos_embed.weight
        key_w = (w.data_ptr(), w._version)
        sp = cache.get(instructions)
        if (
            sp is not None
            and sp.vision_pos_key == key_w
            and sp.ids.device == self.device
            and sp.rope[0].dtype == self.dtype
        ):
            return sp
        dev = self.device
        with torch.no_grad():
            ids, valid = self.tokenize(instructions, dev)
            pos = self.position_ids(ids, valid, valid)
            n_cam = len(self.schema.cameras)
            b = ids.shape[0]
            ph, pw = self.image_size[0] // self.patch_size, self.image_size[1] // self.patch_size
            grid = torch.tensor([[1, ph, pw]] * (b * n_cam), dtype=torch.long, device=dev)
            rot = vis.rot_pos_emb(grid)
            emb = torch.cat((rot, rot), dim=-1)
            vision_pos = vis.fast_pos_embed_interpolate(grid)
            lm = self.language_model
            embeds = torch.zeros(b, ids.shape[1], lm.config.hidden_size, device=dev, dtype=self.dtype)
            from transformers.masking_utils import create_causal_mask

            attn_mask = create_causal_mask(
                config=lm.config,
                inputs_embeds=embeds,
                attention_mask=valid,
                past_key_values=None,
                position_ids=None,
            )
            sp = StaticPrefix(
                ids=ids,
                valid=valid,
                pos=pos,
                image_index=torch.nonzero((ids == self.image_token_id).flatten()).flatten(),
                rope=lm.rotary_emb(embeds, pos),
                attn_mask=attn_mask,
                vision_rope=(emb.cos(), emb.sin()),
                vision_pos=vision_pos,
                vision_pos_key=key_w,
            )
        if len(cache) >= 256:
            cache.clear()
        cache[instructions] = sp
        return sp

    def vision_static(
        self, patches: Tensor, vision_pos: Tensor, cos: Tensor, sin: Tensor, n_images: int
    ) -> tuple[Tensor, tuple[Tensor, ...]]:
        """The vision tower on ``n_images`` same-size images: (merged image embeddings, DeepStack
        features), as ``Qwen3VLVisionModel.forward`` computes them, without host syncs."""
        vis = self.vlm.model.visual
        x = vis.patch_embed(patches.type(vis.dtype)) + vision_pos
        deep = []
        for i, blk in enumerate(vis.blocks):
            x = vision_block(blk, x, (cos, sin), n_images)
            if i in vis.deepstack_visual_indexes:
                deep.append(vis.deepstack_merger_list[vis.deepstack_visual_indexes.index(i)](x))
        return vis.merger(x), tuple(deep)

    def lm_static(
        self,
        ids: Tensor,
        image_index: Tensor,
        image_embeds: Tensor,
        deepstack: tuple[Tensor, ...],
        cos: Tensor,
        sin: Tensor,
        attn_mask: Any,
    ) -> Tensor:
        """The LLM over the prefix (image embeddings merged, DeepStack added to the first layers'
        image positions) as ``Qwen3VLTextModel.forward``; index writes instead of boolean masks."""
        lm = self.language_model
        x = lm.embed_tokens(ids)
        b, n, d = x.shape
        x = x.reshape(b * n, d).index_copy(0, image_index, image_embeds.to(x.dtype)).reshape(b, n, d)
        for i, layer in enumerate(lm.layers):
            x = layer(
                x,
                attention_mask=attn_mask,
                position_ids=None,
                past_key_values=None,
                position_embeddings=(cos, sin),
            )
            if i < len(deepstack):
                flat = x.reshape(b * n, d)
                flat = flat.index_copy(
                    0, image_index, flat.index_select(0, image_index) + deepstack[i].to(x.dtype)
                )
                x = flat.reshape(b, n, d)
        return lm.norm(x)

    def encode_static(self, obs: Observation, *, want_layer_kv: bool = False) -> Features:
        """``encode`` for static shapes (see ``static_applies``), same Features."""
        sp = self.static_inputs(tuple(obs.instruction))
        pixels, _ = self.camera_pixels(obs)
        n_images = pixels.shape[0] * pixels.shape[1]
        patches = patch_rows(pixels.flatten(0, 1), self.patch_size, self.merge_size, self.temporal_patch_size)
        token = _KV_RECORD.set({}) if want_layer_kv else None
        try:
            embeds, deep = self.vision_static(patches, sp.vision_pos, *sp.vision_rope, n_images)
            tokens = self.lm_static(sp.ids, sp.image_index, embeds, deep, *sp.rope, sp.attn_mask)
            record = _KV_RECORD.get()
        finally:
            if token is not None:
                _KV_RECORD.reset(token)
        layer_kv: tuple[tuple[Tensor, Tensor], ...] = ()
        cache = None
        if want_layer_kv:
            assert record is not None
            layer_kv = tuple(record[id(layer.self_attn)] for layer in self.language_model.layers)
            next_pos = sp.pos.amax(0).masked_fill(~sp.valid, -1).amax(1) + 1
            cache = PrefixCache(kv=layer_kv, mask=sp.valid, next_pos=next_pos)
        return Features(
            tokens=tokens,
            mask=sp.valid,
            layers=(),
            layer_kv=layer_kv,
            lm=HFLanguageModel(self, cache, obs),
            cache=cache,
        )

    def encode(self, obs: Observation, *, want_layer_kv: bool = False) -> Features:
        if self.static_prefix and self.static_applies():
            feats = self.encode_static(obs, want_layer_kv=want_layer_kv)
        else:
            feats = super().encode(obs, want_layer_kv=want_layer_kv)
        if self.action_token_id is None:
            return feats
        ids, valid = self.tokenize(obs.instruction, feats.tokens.device)  # cached token ids
        queries = self.gather_action_queries(ids, valid, feats.tokens)
        return dataclasses.replace(feats, extras={**feats.extras, "action_queries": queries})


def preset_param_counts() -> dict[str, tuple[int, int, str]]:
    """Full-size presets built on the meta device: name -> (built, published, source)."""
    return preset_param_counts_for(Qwen3VLBackbone)
