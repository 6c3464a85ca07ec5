"""SmolVLM2 / Idefics3 backbone (transformers' ``SmolVLMForConditionalGeneration``).

The VLM of lerobot's SmolVLA and of G0Tiny: a SigLIP tower at 512 px (16 px patches), a pixel
shuffle with scale factor 4 and a projection into the 960-wide SmolLM2 decoder, so one 512 px camera
is 32 x 32 / 16 = 64 tokens. Images are padded to square (keeping the aspect ratio, as SmolVLA's
``resize_with_pad``) and normalized to [-1, 1].

``prefix`` picks how the prefix is built:

- ``"chat"`` (default): SmolVLM2's chat template; each camera is the processor's unsplit image
  string ``<fake_token_around_image><global-img><image>*64<fake_token_around_image>``; causal
  attention, exactly what transformers' model computes for the processor's inputs.
- ``"smolvla"``: lerobot SmolVLA's ``embed_prefix`` (0.6.1): the cameras' 64 image embeddings back to
  back with no special tokens, then the instruction (newline-terminated, at most
  ``max_instruction_tokens`` tokens as SmolVLA's tokenizer step truncates to 48); image and text
  embeddings scaled by sqrt(hidden); bidirectional attention over the valid prefix; positions
  ``cumsum(mask) - 1``; RoPE base 10000 (SmolVLA's ``apply_rope`` hard-codes it, whatever the
  checkpoint's config says). With ``want_layer_kv`` the per-layer K/V are then the ones SmolVLA's
  prefill stores for its expert. SmolVLA appends its state token to the prefix; a head gets the
  same result by running ``Features.lm.step(state_embedding, Features.cache)``: the state token
  attends to the whole prefix, the prefix does not see it, and the returned cache holds its K/V.
- ``"g0tiny"``: GalaxeaVLA G0Tiny's prefix (GalaxeaZero at 55d09c8). Text
  ``'{bos}User: [Low]: {instruction}<end_of_utterance>\nAssistant:'`` tokenized without special
  tokens, padded with the text pad id (2) or cut to ``max_text_tokens`` (55); after its first 3 tokens
  one ``<fake_token_around_image><global-img><image>*64<fake_token_around_image>`` block per camera
  (3 x 67 + 55 = 256 tokens). Valid = not the pad id. Text embeddings x sqrt(hidden), image features
  x1 (GalaxeaZero divides them by sqrt(hidden) before its joint model multiplies everything back).
  Every LLM layer is G0Tiny's VLM mixture: bidirectional over the valid prefix, positions 1..N
  (padding included), RoPE with the config's base (100000), logits soft-capped ``tanh(x/50)*50``
  before the mask, float32 softmax (a plain loop over the LLM's own modules, not transformers'
  attention, which has no soft-cap for Llama). Images are resized plainly to the tower's size
  (512 x 512, bilinear with antialiasing, rounded to uint8 levels: torchvision's Resize of uint8
  frames), and the tower's patch positions are G0Tiny's (see ``_g0tiny_vision``). The recorded per-layer K/V are what the flow head's ``pattern: g0tiny``
  joins in every layer; G0Tiny has no LM head (the ``g0tiny`` preset ties it to the embeddings).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import torch
from torch import Tensor, nn

from plug_vla.backbones.hf_vlm import (
    _IDS_CACHE_MAX,
    HFVLMBackbone,
    VLMConfig,
    check_divisible,
    preset_param_counts_for,
    standin_tokenizer,
)
from plug_vla.core.attention import apply_rope, rope_cos_sin, softcap_attention
from plug_vla.core.config import ConfigError
from plug_vla.core.contracts import ContractError

# transformers' SmolVLM DEFAULT_CHAT_TEMPLATE, the chat template SmolVLM2 checkpoints publish.
SMOLVLM_CHAT_TEMPLATE = (
    "<|im_start|>{% for message in messages %}{{message['role'] | capitalize}}"
    "{% if message['content'][0]['type'] == 'image' %}{{':'}}{% else %}{{': '}}{% endif %}"
    "{% for line in message['content'] %}{% if line['type'] == 'text' %}{{line['text']}}"
    "{% elif line['type'] == 'image' %}{{ '<image>' }}{% elif line['type'] == 'video' %}{{ '<video>' }}"
    "{% endif %}{% endfor %}<end_of_utterance>\n{% endfor %}{% if add_generation_prompt %}{{ 'Assistant:' }}{% endif %}"
)

PRESETS: dict[str, dict[str, Any]] = {
    # Tiny random-init architecture for tests: 2 LLM layers, hidden 64, 32 px images -> 16 tokens.
    "tiny": {
        "image_token_id": 261,
        "scale_factor": 2,
        "pad_token_id": 257,
        "tie_word_embeddings": False,
        "text_config": {
            "model_type": "llama",
            "vocab_size": 272,
            "hidden_size": 64,
            "intermediate_size": 128,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "head_dim": 16,
            "max_position_embeddings": 1024,
            "rope_theta": 100000.0,
            "rms_norm_eps": 1e-5,
            "bos_token_id": 256,
            "eos_token_id": 257,
            "pad_token_id": 257,
            "tie_word_embeddings": False,
        },
        "vision_config": {
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "image_size": 32,
            "patch_size": 4,
        },
    },
    # huggingface.co/HuggingFaceTB/SmolVLM2-500M-Video-Instruct/blob/main/config.json, as assembled in
    # /work/shared/anchors/lerobot_smolvla/smolvlm2_500m_cfg/config.json (the SmolVLA anchor).
    "smolvlm2-500m-video-instruct": {
        "image_token_id": 49190,
        "scale_factor": 4,
        "pad_token_id": 128002,
        "vocab_size": 49280,
        "tie_word_embeddings": False,
        "text_config": {
            "model_type": "llama",
            "architectures": ["VLlama3ForCausalLM"],
            "hidden_size": 960,
            "intermediate_size": 2560,
            "num_hidden_layers": 32,
            "num_attention_heads": 15,
            "num_key_value_heads": 5,
            "head_dim": 64,
            "hidden_act": "silu",
            "max_position_embeddings": 8192,
            "rms_norm_eps": 1e-05,
            "rope_theta": 100000,
            "attention_bias": False,
            "attention_dropout": 0.0,
            "mlp_bias": False,
            "vocab_size": 49280,
            "tie_word_embeddings": False,
            "bos_token_id": 1,
            "eos_token_id": 2,
            "pad_token_id": 2,
            "initializer_range": 0.02,
        },
        "vision_config": {
            "model_type": "smolvlm_vision",
            "hidden_size": 768,
            "intermediate_size": 3072,
            "num_hidden_layers": 12,
            "num_attention_heads": 12,
            "num_channels": 3,
            "image_size": 512,
            "patch_size": 16,
            "hidden_act": "gelu_pytorch_tanh",
            "layer_norm_eps": 1e-06,
            "attention_dropout": 0.0,
            "initializer_range": 0.02,
        },
    },
}

# G0Tiny's VLM (GalaxeaVLA configs/model/vla/g0tiny.yaml): SmolVLM2-500M's first 16 text layers, no LM
# head (tied to the embeddings here: no parameters of its own), text padded with id 2. Use with
# prefix: g0tiny and the flow head's g0tiny preset.
PRESETS["g0tiny"] = {
    **PRESETS["smolvlm2-500m-video-instruct"],
    "tie_word_embeddings": True,
    "text_config": {
        **PRESETS["smolvlm2-500m-video-instruct"]["text_config"],
        "num_hidden_layers": 16,
        "tie_word_embeddings": True,
    },
}

PUBLISHED: dict[str, tuple[int, str]] = {
    "smolvlm2-500m-video-instruct": (
        507_482_304,
        "huggingface.co/api/models/HuggingFaceTB/SmolVLM2-500M-Video-Instruct safetensors.total",
    ),
}

SMOLVLA_ROPE_BASE = 10_000.0  # lerobot smolvlm_with_expert.apply_rope(max_wavelength=10_000)
# GalaxeaZero's SmolVLM2Tokenizer prompt (its processor writes the instruction as "[Low]: {task}")
G0TINY_TEMPLATE = "{bos}User: [Low]: {instruction}<end_of_utterance>\nAssistant:"


@dataclass
class SmolVLMBackboneConfig(VLMConfig):
    """``VLMConfig`` plus the prefix layout (see the module docstring)."""

    prefix: Literal["chat", "smolvla", "g0tiny"] = "chat"
    max_instruction_tokens: int | None = None  # "smolvla": None means lerobot's default of 48
    max_text_tokens: int = 55  # "g0tiny": the text is padded (or cut) to this many tokens
    softcap: float = 50.0  # "g0tiny": tanh soft-cap of every attention logit

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.prefix in ("smolvla", "g0tiny") and self.prompt is not None:
            raise ValueError(f'prompt does not apply to prefix "{self.prefix}" (its layout is fixed)')


class SmolVLMBackbone(HFVLMBackbone):
    """SmolVLM2 / Idefics3 prefix encoder; see the module docstring."""

    Config: ClassVar[type] = SmolVLMBackboneConfig
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = PRESETS
    PUBLISHED: ClassVar[dict[str, tuple[int, str]]] = PUBLISHED
    family: ClassVar[str] = "SmolVLM"
    model_types: ClassVar[tuple[str, ...]] = ("smolvlm", "idefics3")
    default_resize: ClassVar[str] = "pad"
    interpolation: ClassVar[str] = "bilinear"
    image_placeholder: ClassVar[str] = "<image>"
    fallback_chat_template: ClassVar[str | None] = SMOLVLM_CHAT_TEMPLATE

    config: SmolVLMBackboneConfig

    @classmethod
    def hf_classes(cls, model_type: str) -> tuple[type, type]:
        if model_type == "idefics3":
            from transformers import Idefics3Config, Idefics3ForConditionalGeneration

            return Idefics3Config, Idefics3ForConditionalGeneration
        from transformers import SmolVLMConfig, SmolVLMForConditionalGeneration

        return SmolVLMConfig, SmolVLMForConditionalGeneration

    @property
    def smolvla(self) -> bool:
        return self.config.prefix == "smolvla"

    @property
    def g0tiny(self) -> bool:
        return self.config.prefix == "g0tiny"

    @property
    def resize_mode(self) -> str:
        # G0Tiny resizes plainly (torchvision Resize to 512 x 512), SmolVLM's processor pads
        return self.config.resize or ("resize_uint8" if self.g0tiny else self.default_resize)

    def adjust_hf_config(self, hf: Any) -> None:
        if self.smolvla:
            text = hf.get_text_config()
            params = dict(getattr(text, "rope_parameters", None) or {})
            params["rope_theta"] = SMOLVLA_ROPE_BASE
            text.rope_parameters = params

    @property
    def language_model(self) -> nn.Module:
        return self.vlm.model.text_model

    def _setup_geometry(self) -> None:
        vc = self.vlm.config.vision_config
        self.patch_size = int(vc.patch_size)
        self.scale_factor = int(self.vlm.config.scale_factor)
        size = self._requested_size((int(vc.image_size), int(vc.image_size)))
        if size[0] != size[1] or size[0] > int(vc.image_size):
            raise ConfigError(
                f"backbone.image_size: SmolVLM takes square images up to {vc.image_size}, got {size}"
            )
        check_divisible(self.family, size, self.patch_size * self.scale_factor)
        self.image_size = size
        self.tokens_per_camera = (size[0] // self.patch_size) ** 2 // self.scale_factor**2
        if self.config.attn_implementation.startswith("flash") and (self.smolvla or self.g0tiny):
            raise ConfigError(
                'prefix "smolvla" needs an explicit attention mask: use sdpa or eager attention'
            )

    def image_block(self) -> str:
        if self.smolvla:
            return "<image>" * self.tokens_per_camera
        return (
            "<fake_token_around_image><global-img>"
            + "<image>" * self.tokens_per_camera
            + "<fake_token_around_image>"
        )

    def _special_token_ids(self) -> dict[str, int]:
        # "smolvla" never tokenizes an image token: image slots are placeholders the features replace
        # (lerobot's SmolVLA tokenizes the instruction alone), so any tokenizer of the model will do
        return {} if self.smolvla else {"<image>": self.image_token_id}

    def _check_special_tokens(self) -> None:
        super()._check_special_tokens()
        if self.g0tiny:
            for tok in ("<fake_token_around_image>", "<global-img>"):
                got = self.tokenizer.convert_tokens_to_ids(tok)
                if got is None or got == self.tokenizer.unk_token_id:
                    raise ConfigError(
                        f"prefix g0tiny: the tokenizer ({self._tokenizer_dir or 'stand-in'}) has no {tok!r} "
                        "token; use SmolVLM2's tokenizer (or one with its image special tokens)"
                    )

    @classmethod
    def make_standin_tokenizer(cls, hf_cfg: Any) -> Any:
        text = hf_cfg.get_text_config()
        specials = {
            "<|im_start|>": getattr(text, "bos_token_id", None),
            "<|im_end|>": getattr(text, "eos_token_id", None),
            "<end_of_utterance>": None,
            "<fake_token_around_image>": None,
            "<global-img>": None,
            "<image>": hf_cfg.image_token_id,
        }
        return standin_tokenizer(
            specials,
            vocab_size=int(text.vocab_size),
            bos="<|im_start|>",
            eos="<end_of_utterance>",
            pad="<|im_end|>",
            chat_template=cls.fallback_chat_template,
        )

    # -- text ---------------------------------------------------------------------------------
    def render_prompt(self, instruction: str, *, expand: bool = True, n_images: int | None = None) -> str:
        if self.g0tiny:
            images = self.image_block() if expand else self.image_placeholder
            text = self._g0tiny_text(instruction)
            return images * len(self.schema.cameras) + text  # the layout; token_ids inserts after 3 tokens
        if not self.smolvla:
            return super().render_prompt(instruction, expand=expand, n_images=n_images)
        images = (self.image_block() if expand else self.image_placeholder) * len(self.schema.cameras)
        return images + self._smolvla_text(instruction)

    @staticmethod
    def _smolvla_text(instruction: str) -> str:
        return instruction if instruction.endswith("\n") else instruction + "\n"

    def _g0tiny_text(self, instruction: str) -> str:
        return G0TINY_TEMPLATE.format(bos=self.tokenizer.bos_token or "", instruction=instruction)

    @property
    def text_pad_id(self) -> int:
        """G0Tiny pads the text with the text config's pad id (2 for SmolVLM2) and masks that id."""
        pad = getattr(self.text_config, "pad_token_id", None)
        return int(pad if pad is not None else self.pad_id)

    def _g0tiny_ids(self, instruction: str) -> list[int]:
        text = list(self.tokenizer(self._g0tiny_text(instruction), add_special_tokens=False)["input_ids"])
        n = self.config.max_text_tokens
        text = (text + [self.text_pad_id] * n)[:n]
        conv = self.tokenizer.convert_tokens_to_ids
        block = (
            [conv("<fake_token_around_image>"), conv("<global-img>")]
            + [self.image_token_id] * self.tokens_per_camera
            + [conv("<fake_token_around_image>")]
        )
        if self.image_token_id in text:
            raise ContractError(f"instruction {instruction!r} contains the image token")
        return text[:3] + block * len(self.schema.cameras) + text[3:]

    def tokenize(
        self, instructions: tuple[str, ...] | list[str], device: torch.device
    ) -> tuple[Tensor, Tensor]:
        ids, valid = super().tokenize(instructions, device)
        if self.g0tiny:  # fixed length: validity is "not the pad id", as G0Tiny's tokenizer step says
            valid = ids.ne(self.text_pad_id)
        return ids, valid

    def token_ids(self, instruction: str) -> list[int]:
        if self.g0tiny:
            ids = self._ids_cache.get(instruction)
            if ids is None:
                ids = self._g0tiny_ids(instruction)
                if len(self._ids_cache) >= _IDS_CACHE_MAX:
                    self._ids_cache.clear()
                self._ids_cache[instruction] = ids
            return ids
        if not self.smolvla:
            return super().token_ids(instruction)
        ids = self._ids_cache.get(instruction)
        if ids is None:
            limit = self.config.max_instruction_tokens or 48
            text = self.tokenizer(self._smolvla_text(instruction), add_special_tokens=True)["input_ids"][
                :limit
            ]
            if self.image_token_id in text:
                raise ContractError(f"instruction {instruction!r} contains the image token")
            ids = [self.image_token_id] * (self.tokens_per_camera * len(self.schema.cameras)) + list(text)
            if len(self._ids_cache) >= _IDS_CACHE_MAX:
                self._ids_cache.clear()
            self._ids_cache[instruction] = ids
        return ids

    @property
    def causal_prefix(self) -> bool:
        return not (self.smolvla or self.g0tiny)  # both are bidirectional

    def position_ids(self, ids: Tensor, valid: Tensor, mask: Tensor) -> Tensor:
        if self.g0tiny:  # 1..N, padding included
            n = ids.shape[1]
            return torch.arange(1, n + 1, device=ids.device).expand(ids.shape[0], n)
        if not self.smolvla:
            return super().position_ids(ids, valid, mask)
        return (mask.long().cumsum(1) - 1).clamp_min(0)

    # -- forward ------------------------------------------------------------------------------
    def accel_parts(self) -> dict[str, Any]:
        """The vision tower + connector (fixed image size: static) and, except for the g0tiny prefix
        (a loop over the LLM's layers of its own), the LLM, not static (prompt length, the state
        token's step)."""
        from plug_vla.core.accel_parts import AccelPart

        parts = {"vision": AccelPart(self, "image_features", static=True)}
        if not self.g0tiny:
            parts["language_model"] = AccelPart(
                self.language_model, "forward", static=False,
                note="the prompt's length follows the instruction; the state token runs as a 1-token step",
            )  # fmt: skip
        return parts

    def image_features(self, pixels: Tensor) -> Tensor:
        """(n, 3, H, W) -> (n, tokens_per_camera, hidden): vision tower + pixel-shuffle connector."""
        m = self.vlm.model
        if self.g0tiny:
            return m.connector(self._g0tiny_vision(pixels))
        return m.connector(m.vision_model(pixel_values=pixels).last_hidden_state)

    def _g0tiny_vision(self, pixels: Tensor) -> Tensor:
        """The SigLIP tower with G0Tiny's patch positions.

        GalaxeaVLA's own SmolVLM vision embeddings bucket patch i of n at ``i / n * (1 - 1e-6)``, which
        lands just below the boundary ``i / n``: on a full image every patch after the first in a row
        (or column) takes the previous one's position embedding (positions 0, 0, 1, ..., n-2).
        transformers' current embeddings give 0, 1, ..., n-1. G0Tiny was trained with the former, so
        this mode computes it; the encoder and post-layernorm are the tower's own."""
        vm = self.vlm.model.vision_model
        emb = vm.embeddings
        x = emb.patch_embedding(pixels.to(emb.patch_embedding.weight.dtype)).flatten(2).transpose(1, 2)
        nh, nw = pixels.shape[-2] // emb.patch_size, pixels.shape[-1] // emb.patch_size
        side = emb.num_patches_per_side
        bounds = torch.arange(1 / side, 1.0, 1 / side, device=pixels.device)
        fh = torch.arange(nh, device=pixels.device, dtype=pixels.dtype) / nh * (1 - 1e-6)
        fw = torch.arange(nw, device=pixels.device, dtype=pixels.dtype) / nw * (1 - 1e-6)
        bh = torch.bucketize(fh, bounds, right=True)
        bw = torch.bucketize(fw, bounds, right=True)
        pos = (bh[:, None] * side + bw).flatten()
        x = x + emb.position_embedding(pos)[None]
        return vm.post_layernorm(vm.encoder(inputs_embeds=x, attention_mask=None).last_hidden_state)

    def forward_prefix(
        self,
        ids: Tensor,
        attention_mask: Tensor,
        position_ids: Tensor,
        pixels: Tensor,
        hidden_states: bool,
        cache: Any = None,
    ) -> Any:
        feats = self.image_features(pixels.flatten(0, 1))  # (B * cams, T, C), ordered as the image tokens
        if self.g0tiny:
            return self._g0tiny_forward(ids, attention_mask, position_ids, feats, hidden_states)
        if not self.smolvla:
            # Passing the features (not the pixels) keeps masked, all-zero cameras: transformers
            # drops all-zero images as batch padding.
            return self.vlm.model(
                input_ids=ids,
                attention_mask=attention_mask,
                position_ids=position_ids,
                image_hidden_states=feats,
                past_key_values=cache,
                use_cache=cache is not None,
                output_hidden_states=hidden_states,
            )
        lm = self.language_model
        scale = math.sqrt(self.feature_dim)
        embeds = lm.get_input_embeddings()(ids) * scale
        is_img = (ids == self.image_token_id).unsqueeze(-1)
        embeds = embeds.masked_scatter(
            is_img, (feats * torch.tensor(scale, dtype=feats.dtype)).to(embeds.dtype)
        )
        b, n = ids.shape
        full = attention_mask[:, None, None, :].expand(b, 1, n, n)
        if self.config.attn_implementation == "eager":
            full = torch.zeros(full.shape, dtype=embeds.dtype, device=embeds.device).masked_fill(
                ~full, torch.finfo(embeds.dtype).min
            )
        return lm(
            inputs_embeds=embeds,
            attention_mask=full,
            position_ids=position_ids,
            past_key_values=cache,
            use_cache=cache is not None,
            output_hidden_states=hidden_states,
        )

    def _g0tiny_forward(
        self, ids: Tensor, valid: Tensor, pos: Tensor, feats: Tensor, hidden_states: bool
    ) -> Any:
        """G0Tiny's VLM mixture over the prefix (module docstring), recording every layer's K/V."""
        from transformers.modeling_outputs import BaseModelOutput

        from plug_vla.backbones.hf_vlm import _KV_RECORD

        lm = self.language_model
        hidden = self.feature_dim
        x = lm.get_input_embeddings()(ids)
        is_img = (ids == self.image_token_id).unsqueeze(-1)
        x = x.masked_scatter(is_img, (feats / hidden**0.5).to(x.dtype))
        x = x * torch.tensor(hidden**0.5, dtype=x.dtype, device=x.device)
        cos_sin = rope_cos_sin(pos, self.head_dim, self.rope_base)
        mask = torch.zeros(valid.shape, dtype=x.dtype, device=x.device).masked_fill(
            ~valid, torch.finfo(x.dtype).min
        )[:, None, None]
        record = _KV_RECORD.get()
        states = [x]
        b, n = ids.shape
        for layer in lm.layers:
            a = layer.self_attn
            heads = a.config.num_attention_heads
            h = layer.input_layernorm(x)
            q = a.q_proj(h).view(b, n, heads, self.head_dim).transpose(1, 2)
            k = a.k_proj(h).view(b, n, self.kv_heads, self.head_dim).transpose(1, 2)
            v = a.v_proj(h).view(b, n, self.kv_heads, self.head_dim).transpose(1, 2)
            k, q = apply_rope(k, *cos_sin), apply_rope(q, *cos_sin)
            if record is not None:
                record[id(a)] = (k, v)
            rep = heads // self.kv_heads
            o = softcap_attention(
                q, k.repeat_interleave(rep, 1), v.repeat_interleave(rep, 1), mask, self.config.softcap
            )
            x = x + a.o_proj(o.transpose(1, 2).reshape(b, n, heads * self.head_dim))
            x = x + layer.mlp(layer.post_attention_layernorm(x))
            states.append(x)
        out = lm.norm(x)
        states[-1] = out
        return BaseModelOutput(last_hidden_state=out, hidden_states=tuple(states) if hidden_states else None)

    @property
    def rope_base(self) -> float:
        text = self.text_config
        params = getattr(text, "rope_parameters", None) or {}
        return float(params.get("rope_theta", getattr(text, "rope_theta", 10_000.0)))


def preset_param_counts() -> dict[str, tuple[int, int, str]]:
    """Full-size presets built on the meta device: name -> (built, published, source)."""
    return preset_param_counts_for(SmolVLMBackbone)
