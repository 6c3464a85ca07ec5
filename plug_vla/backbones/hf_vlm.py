"""Shared machinery for backbones built on transformers' own VLM classes (Qwen-VL, SmolVLM, PaliGemma).

Each backbone file names its transformers classes, presets and the few things that differ (how
pixels reach the vision tower, the prompt format, position ids); this module does the rest once:

- building: a local pretrained folder (``from_pretrained(dir, local_files_only=True)``), a saved
  assets folder or a preset/config dict (random init), dropping LLM layers past ``layers``, LoRA,
  gradient checkpointing, freezing;
- preprocessing on the model's device: uint8 cameras are resized and normalized in torch, the
  instruction goes through the model's own tokenizer and chat template (tokenized once per distinct
  instruction and cached: robot datasets repeat a handful of instructions);
- per-layer prefix K/V: the LLM's attention implementation is wrapped (transformers'
  ``AttentionInterface``) so the keys (after k_proj, k-norm and RoPE) and values the attention
  actually consumed are recorded while ``encode`` runs. This is exactly the per-layer cache
  lerobot's SmolVLA expert reads, and unlike ``past_key_values`` it survives gradient
  checkpointing (transformers drops the cache in checkpointed layers).
"""

from __future__ import annotations

import contextvars
import copy
import fnmatch
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from plug_vla.backbones.base import Backbone, Preprocessing
from plug_vla.backbones.lm import HFLanguageModel, PrefixCache
from plug_vla.core.config import ConfigError
from plug_vla.core.contracts import ContractError, Features, Observation, Schema
from plug_vla.core.registry import did_you_mean

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
_IDS_CACHE_MAX = 65536


@dataclass
class VLMConfig:
    """Config shared by the transformers VLM backbones.

    Exactly one source of the architecture: ``pretrained`` (a LOCAL folder in Hugging Face layout:
    config.json, safetensors, tokenizer and processor files), ``preset`` (a name in the backbone's
    ``PRESETS``) or ``config`` alone (the transformers config class's defaults overridden by it).
    ``config`` also overrides a preset or a pretrained config (nested dicts merge).
    """

    pretrained: str | None = None
    preset: str | None = None
    config: dict[str, Any] | None = None
    tokenizer: str | None = None  # folder with tokenizer/processor files; defaults to ``pretrained``
    layers: int | None = None  # keep the first N LLM layers (SmolVLA keeps 16 of 32, GR00T 12)
    expose_layers: list[int] = field(default_factory=list)  # hidden_states indices for Features.layers
    freeze: list[str] = field(default_factory=list)  # fnmatch patterns over parameter names
    lora: dict[str, Any] | None = None  # peft LoRA on the LLM: r, alpha, dropout, target_modules
    gradient_checkpointing: bool = False
    attn_implementation: str = "sdpa"
    dtype: Literal["float32", "bfloat16"] = "float32"
    allow_missing_cameras: bool = False  # mask any camera's tokens when missing, not only optional ones
    image_size: int | tuple[int, int] | None = None  # per-camera (H, W) the vision tower sees
    # None: the backbone's default; "pad_left_top": lerobot SmolVLA's resize_with_pad (truncated size,
    # bilinear without antialiasing, black bars on the left and top); "processor": as transformers'
    # torchvision image processors do it (the uint8 image resized and rounded back to uint8, then the
    # fused rescale + normalize), so pixels match a reference that fed the HF processor exactly
    # "resize_uint8": plain resize rounded to uint8 levels (torchvision's Resize of uint8 frames, G0Tiny)
    resize: Literal["resize", "pad", "pad_left_top", "processor", "resize_uint8"] | None = None
    prompt: str | None = None  # "{images}...{instruction}" format string instead of the chat template
    lm_reserved_tail: int | None = None  # Features.lm.reserved_tail override (FAST vocabulary mapping)

    def __post_init__(self) -> None:
        if self.pretrained is not None and self.preset is not None:
            raise ValueError("set either pretrained or preset, not both")
        if self.layers is not None and self.layers < 1:
            raise ValueError(f"layers must be >= 1, got {self.layers}")
        if self.prompt is not None and "{instruction}" not in self.prompt:
            raise ValueError("prompt must contain {instruction}")


# ---------------------------------------------------------------------------------------------
# Recording the K/V the LLM's attention consumes
# ---------------------------------------------------------------------------------------------
_KV_RECORD: contextvars.ContextVar[dict[int, tuple[Tensor, Tensor]] | None] = contextvars.ContextVar(
    "plug_vla_kv_record", default=None
)


def _recording_attention(base: str) -> Callable[..., Any]:
    from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS

    def attention(
        module: nn.Module, query: Tensor, key: Tensor, value: Tensor, *args: Any, **kwargs: Any
    ) -> Any:
        record = _KV_RECORD.get()
        if record is not None:
            record[id(module)] = (key, value)
        if base == "eager":  # each modeling file defines its own eager attention
            fn = sys.modules[type(module).__module__].eager_attention_forward
        else:
            fn = ALL_ATTENTION_FUNCTIONS[base]
        return fn(module, query, key, value, *args, **kwargs)

    return attention


def install_kv_recorder(language_model: nn.Module, base: str) -> None:
    """Point the LLM's attention at a wrapper of ``base`` that records (key, value) per layer."""
    from transformers.masking_utils import ALL_MASK_ATTENTION_FUNCTIONS, AttentionMaskInterface
    from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS, AttentionInterface

    if base != "eager" and base not in ALL_ATTENTION_FUNCTIONS:
        raise ConfigError(f"attn_implementation {base!r} is not available in transformers")
    name = f"plug_vla_kv_{base}"
    if name not in ALL_ATTENTION_FUNCTIONS:
        AttentionInterface.register(name, _recording_attention(base))
        AttentionMaskInterface.register(name, ALL_MASK_ATTENTION_FUNCTIONS[base])
    seen: set[int] = set()
    for cfg in [language_model.config, *(layer.self_attn.config for layer in language_model.layers)]:
        if id(cfg) not in seen:
            seen.add(id(cfg))
            cfg._attn_implementation = name


# ---------------------------------------------------------------------------------------------
# Tokenizer for random-init architectures
# ---------------------------------------------------------------------------------------------
def standin_tokenizer(
    specials: dict[str, int | None],
    *,
    vocab_size: int,
    bos: str | None = None,
    eos: str | None = None,
    pad: str | None = None,
    chat_template: str | None = None,
) -> Any:
    """A byte-level tokenizer with the model's special tokens at the model config's ids.

    Used when a random-init architecture has no tokenizer folder: without pretrained weights token
    identity carries no meaning, only the prompt's structure (special tokens, image placeholders,
    length) does. Special tokens with ``None`` ids take the lowest free ids; unused ids below the
    largest one are filled so the vocabulary has no holes.
    """
    from tokenizers import AddedToken, Regex, Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast
    from transformers.convert_slow_tokenizer import bytes_to_unicode

    taken = {i for i in specials.values() if i is not None}
    if len(taken) != sum(i is not None for i in specials.values()):
        raise ConfigError(f"special tokens share ids: {specials}")
    vocab: dict[str, int] = {tok: i for tok, i in specials.items() if i is not None}
    free = (i for i in range(vocab_size * 4) if i not in taken)
    for _byte, ch in sorted(bytes_to_unicode().items()):
        vocab[ch] = next(free)
    for tok, i in specials.items():
        if i is None:
            vocab[tok] = next(free)
    top = max(vocab.values())
    if top >= vocab_size:
        raise ConfigError(
            f"a byte-level stand-in tokenizer needs {top + 1} ids but the model's vocabulary has {vocab_size}: "
            "give a tokenizer folder (tokenizer=...) or a larger vocab_size"
        )
    used = set(vocab.values())
    vocab.update({f"<|standin_unused_{i}|>": i for i in range(top) if i not in used})
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token=None))
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
            pre_tokenizers.Split(Regex("."), "isolated"),
        ]
    )
    tok.decoder = decoders.ByteLevel()
    tok.add_special_tokens([AddedToken(s, special=True, normalized=False) for s in specials])
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, bos_token=bos, eos_token=eos, pad_token=pad)
    if chat_template is not None:
        fast.chat_template = chat_template
    return fast


# ---------------------------------------------------------------------------------------------
# Image helpers (torch, on the images' device)
# ---------------------------------------------------------------------------------------------
def resize_images(images: Tensor, size: tuple[int, int], mode: str, interpolation: str) -> Tensor:
    """(B, 3, H, W) uint8 -> (B, 3, h, w) float in [0, 1]; "pad" keeps the aspect ratio (black bars)."""
    if mode == "resize_uint8" and tuple(images.shape[-2:]) != tuple(size):
        # torchvision's Resize of a uint8 tensor (GalaxeaVLA's image transform): interpolate the 0..255
        # values, round back to uint8 levels, then scale
        kw8: dict[str, Any] = {"mode": interpolation, "antialias": interpolation != "nearest"}
        if interpolation != "nearest":
            kw8["align_corners"] = False
        return F.interpolate(images.float(), size=size, **kw8).round_().clamp_(0, 255).div_(255.0)
    x = images.float().div_(255.0)
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if mode == "pad_left_top":  # lerobot.policies.common.vla_utils.resize_with_pad (SmolVLA)
        h, w = x.shape[-2:]
        ratio = max(w / size[1], h / size[0])
        nh, nw = int(h / ratio), int(w / ratio)
        x = F.interpolate(x, size=(nh, nw), mode="bilinear", align_corners=False)
        return F.pad(x, (max(0, size[1] - nw), 0, max(0, size[0] - nh), 0), value=0.0)
    kw: dict[str, Any] = {"mode": interpolation, "antialias": True}
    if interpolation != "nearest":
        kw["align_corners"] = False
    if mode == "pad":
        h, w = x.shape[-2:]
        scale = min(size[0] / h, size[1] / w)
        nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
        x = F.interpolate(x, size=(nh, nw), **kw).clamp_(0.0, 1.0)
        ph, pw = size[0] - nh, size[1] - nw
        return F.pad(x, (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2), value=0.0)
    return F.interpolate(x, size=size, **kw).clamp_(0.0, 1.0)


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------
def deep_update(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Nested-dict merge (sub-configs like text_config merge key by key)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_update(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def meta_param_count(model_class: type, config_class: type, hf_config: dict[str, Any]) -> int:
    """Parameters of an architecture built on the meta device (no memory, no weights); tied once."""
    cfg = config_class(**copy.deepcopy(hf_config))
    with torch.device("meta"):
        model = model_class(cfg)
    return sum(p.numel() for p in model.parameters())


def _read_json(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text()) if path.is_file() else {}


def _read_chat_template(folder: Path, tokenizer: Any) -> str | None:
    """The chat template wherever the folder keeps it (processor files first, as processors do)."""
    jinja = folder / "chat_template.jinja"
    if jinja.is_file():
        return jinja.read_text()
    for name in ("chat_template.json", "processor_config.json"):
        t = _read_json(folder / name).get("chat_template")
        if isinstance(t, str):
            return t
    t = getattr(tokenizer, "chat_template", None)
    return t if isinstance(t, str) else None


class HFVLMBackbone(Backbone):
    """Base of the transformers VLM backbones; subclasses fill in the class attributes and hooks.

    The prefix is one token sequence per sample: the prompt (chat template or ``prompt``) with one
    image block per schema camera, in schema order. Masked or missing cameras (where allowed) keep
    their slots so shapes stay static; their image tokens are False in ``Features.mask`` and in the
    LLM's attention mask.
    """

    Config: ClassVar[type] = VLMConfig
    has_language_model: ClassVar[bool] = True
    supports_layer_kv: ClassVar[bool] = True

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}
    PUBLISHED: ClassVar[dict[str, tuple[int, str]]] = {}  # preset -> (published parameter count, source)
    family: ClassVar[str] = ""
    model_types: ClassVar[tuple[str, ...]] = ()
    default_resize: ClassVar[str] = "resize"
    interpolation: ClassVar[str] = "bicubic"
    default_mean: ClassVar[tuple[float, float, float]] = (0.5, 0.5, 0.5)
    default_std: ClassVar[tuple[float, float, float]] = (0.5, 0.5, 0.5)
    image_placeholder: ClassVar[str] = ""  # what the chat template writes for one image
    add_special_tokens: ClassVar[bool] = True  # as the model's processor tokenizes
    fallback_chat_template: ClassVar[str | None] = None
    first_position: ClassVar[int] = 0  # position id of the first token (PaliGemma counts from 1)
    padding_side: str = "right"  # where ``tokenize`` pads a batch (instance attribute where configurable)

    def __init__(self, config: VLMConfig, schema: Schema, assets: Path | str | None = None) -> None:
        super().__init__(config, schema, assets)
        if not schema.cameras:
            raise ContractError(f"{type(self).__name__} needs at least one camera in the schema")
        assets_dir = Path(assets) if assets is not None else None
        hf_cfg, weights = self._resolve_config(config, assets_dir)
        self.vlm = self._build_model(hf_cfg, weights)
        tok_dir = assets_dir or (Path(config.tokenizer) if config.tokenizer else None) or weights
        self._load_tokenizer(tok_dir)
        self._setup_geometry()
        self._check_special_tokens()
        self._ids_cache: dict[str, list[int]] = {}
        n_hidden = len(self.language_model.layers) + 1
        for i in config.expose_layers:
            if not -n_hidden <= i < n_hidden:
                raise ConfigError(
                    f"backbone.expose_layers: {i} is out of range for {n_hidden} hidden states "
                    f"(0 = embeddings, {n_hidden - 1} = last kept layer)"
                )
        self._expose = tuple(i % n_hidden for i in config.expose_layers)
        install_kv_recorder(self.language_model, config.attn_implementation)
        if config.lora:
            self._apply_lora(dict(config.lora))
        if config.gradient_checkpointing:
            self.vlm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        if config.freeze:
            self._freeze_checked(config.freeze)
        # tied weights (e.g. Qwen2.5-VL-3B's lm_head = embed_tokens): one tensor in the state dict,
        # as save_pretrained writes it; safetensors refuses two names for one storage
        self.register_state_dict_post_hook(_drop_tied)
        self.register_load_state_dict_pre_hook(_fill_tied)

    def tied_aliases(self) -> dict[str, str]:
        """Parameter name -> the first name of the same tensor, for every second name of a tied weight."""
        first: dict[int, str] = {}
        out: dict[str, str] = {}
        for name, p in self.named_parameters(remove_duplicate=False):
            if id(p) in first:
                out[name] = first[id(p)]
            else:
                first[id(p)] = name
        return out

    # -- building -------------------------------------------------------------------------------
    @classmethod
    def hf_classes(cls, model_type: str) -> tuple[type, type]:
        """(transformers config class, model class) for a config.json ``model_type``."""
        raise NotImplementedError

    @classmethod
    def preset_config(cls, name: str) -> dict[str, Any]:
        if name not in cls.PRESETS:
            raise ConfigError(
                f"backbone.preset: unknown preset {name!r} for {cls.family}.{did_you_mean(name, list(cls.PRESETS))} "
                f"Presets: {', '.join(cls.PRESETS)}"
            )
        return copy.deepcopy(cls.PRESETS[name])

    def _resolve_config(self, cfg: VLMConfig, assets: Path | None) -> tuple[Any, Path | None]:
        """The transformers config to build, and the folder to load weights from (None: random init)."""
        from transformers import AutoConfig

        weights: Path | None = None
        if assets is not None:
            hf = AutoConfig.from_pretrained(assets, local_files_only=True)
            self._check_model_type(hf.model_type, assets)
        elif cfg.pretrained is not None:
            weights = Path(cfg.pretrained)
            if not (weights / "config.json").is_file():
                raise ConfigError(
                    f"backbone.pretrained: {weights} is not a local Hugging Face folder (no config.json); "
                    "download the model yourself and point pretrained at the folder"
                )
            hf = AutoConfig.from_pretrained(weights, local_files_only=True)
            self._check_model_type(hf.model_type, weights)
            if cfg.config:
                hf = type(hf).from_dict(deep_update(hf.to_dict(), cfg.config))
        else:
            if cfg.preset is None and not cfg.config:
                raise ConfigError(
                    f"backbone: set pretrained (a local folder), preset ({', '.join(self.PRESETS)}) or config"
                )
            base = self.preset_config(cfg.preset) if cfg.preset is not None else {}
            merged = deep_update(base, cfg.config or {})
            config_class, _ = self.hf_classes(self.model_types[0])
            hf = config_class(**merged)
        if cfg.layers is not None:
            text = hf.get_text_config()
            have = int(text.num_hidden_layers)
            if cfg.layers > have:
                raise ConfigError(f"backbone.layers: {cfg.layers} > the LLM's {have} layers")
            text.num_hidden_layers = cfg.layers
            if isinstance(getattr(text, "layer_types", None), list):
                text.layer_types = text.layer_types[: cfg.layers]
        self.adjust_hf_config(hf)
        return hf, weights

    def adjust_hf_config(self, hf: Any) -> None:
        """Last changes to the transformers config before the model is built (hook)."""

    def _check_model_type(self, model_type: str, where: Path) -> None:
        if model_type not in self.model_types:
            raise ConfigError(
                f"{where} holds a {model_type!r} model; the {self.family} backbone takes {', '.join(self.model_types)}"
            )

    def _build_model(self, hf_cfg: Any, weights: Path | None) -> nn.Module:
        _, model_class = self.hf_classes(hf_cfg.model_type)
        kw = {"attn_implementation": self.config.attn_implementation, "dtype": DTYPES[self.config.dtype]}
        if weights is not None:
            return model_class.from_pretrained(weights, config=hf_cfg, local_files_only=True, **kw)
        return model_class._from_config(hf_cfg, **kw)

    def _load_tokenizer(self, folder: Path | None) -> None:
        from transformers import AutoTokenizer

        self._tokenizer_dir = folder
        if folder is not None:
            self.tokenizer = AutoTokenizer.from_pretrained(folder, local_files_only=True)
            self.chat_template = _read_chat_template(folder, self.tokenizer) or self.fallback_chat_template
            self.processor_files = {
                name: _read_json(folder / name)
                for name in ("preprocessor_config.json", "processor_config.json")
            }
        else:
            self.tokenizer = self.make_standin_tokenizer(self.vlm.config)
            self.chat_template = self.fallback_chat_template
            self.processor_files = {}

    @classmethod
    def make_standin_tokenizer(cls, hf_cfg: Any) -> Any:
        """The byte-level stand-in tokenizer for this architecture (see ``standin_tokenizer``)."""
        raise NotImplementedError

    def _apply_lora(self, spec: dict[str, Any]) -> None:
        from peft import LoraConfig, inject_adapter_in_model

        r = int(spec.pop("r", 16))
        alpha = spec.pop("alpha", spec.pop("lora_alpha", 2 * r))
        dropout = spec.pop("dropout", spec.pop("lora_dropout", 0.0))
        targets = spec.pop("target_modules", list(LORA_TARGETS))
        try:
            lora_cfg = LoraConfig(r=r, lora_alpha=alpha, lora_dropout=dropout, target_modules=targets, **spec)
        except TypeError as e:
            raise ConfigError(f"backbone.lora: {e}") from e
        inject_adapter_in_model(lora_cfg, self.language_model)
        for name, p in self.language_model.named_parameters():  # LoRA trains adapters, not the base LLM
            p.requires_grad_("lora_" in name)

    def _freeze_checked(self, patterns: list[str]) -> None:
        names = [n for n, _ in self.named_parameters()]
        for pat in patterns:
            if not any(fnmatch.fnmatchcase(n, pat) for n in names):
                raise ConfigError(
                    f"backbone.freeze: pattern {pat!r} matches no parameter (names look like {names[0]!r})"
                )
        self.freeze(patterns)

    # -- geometry and tokens (hooks) ----------------------------------------------------------
    def _setup_geometry(self) -> None:
        """Set ``image_size`` and ``tokens_per_camera`` from the config and the architecture."""
        raise NotImplementedError

    def _special_token_ids(self) -> dict[str, int]:
        """Token string -> id the model config expects (checked against the tokenizer)."""
        return {}

    def _check_special_tokens(self) -> None:
        for tok, want in self._special_token_ids().items():
            got = self.tokenizer.convert_tokens_to_ids(tok)
            if got != want:
                raise ConfigError(
                    f"tokenizer ({self._tokenizer_dir or 'stand-in'}) maps {tok!r} to {got}, "
                    f"but the model config expects {want}"
                )
        pad = self.tokenizer.pad_token_id
        if pad is None:
            pad = self.tokenizer.eos_token_id if self.tokenizer.eos_token_id is not None else 0
        self.pad_id = int(pad)

    def _requested_size(self, default: tuple[int, int]) -> tuple[int, int]:
        s = self.config.image_size
        if s is None:
            return default
        return (int(s), int(s)) if isinstance(s, int) else (int(s[0]), int(s[1]))

    @property
    def image_token_id(self) -> int:
        return int(self.vlm.config.image_token_id)

    def image_block(self) -> str:
        """The expanded text of one camera's image (what the processor puts for the placeholder)."""
        raise NotImplementedError

    # -- declarations -------------------------------------------------------------------------
    @property
    def language_model(self) -> nn.Module:
        """The decoder stack (``.layers``, ``.embed_tokens``, ``.norm``)."""
        raise NotImplementedError

    @property
    def lm_head(self) -> nn.Linear:
        return self.vlm.lm_head

    @property
    def text_config(self) -> Any:
        return self.vlm.config.get_text_config()

    @property
    def feature_dim(self) -> int:
        return int(self.text_config.hidden_size)

    @property
    def kv_heads(self) -> int:
        return int(self.language_model.layers[0].self_attn.config.num_key_value_heads)

    @property
    def head_dim(self) -> int:
        return int(self.language_model.layers[0].self_attn.head_dim)

    @property
    def kv_dim(self) -> int:
        """Width of one layer's K (or V) per token: kv_heads x head_dim (HeadSpec.backbone_kv_dim)."""
        return self.kv_heads * self.head_dim

    def num_layers_exposed(self) -> int:
        return len(self.language_model.layers)

    @property
    def image_processor_config(self) -> dict[str, Any]:
        """The image processor's settings: preprocessor_config.json, or the ``image_processor`` entry
        of processor_config.json (how transformers 5 saves a processor)."""
        pre = self.processor_files.get("preprocessor_config.json") or {}
        if not pre:
            pre = (self.processor_files.get("processor_config.json") or {}).get("image_processor") or {}
        return pre

    @property
    def mean_std(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        pre = self.image_processor_config
        return tuple(pre.get("image_mean", self.default_mean)), tuple(pre.get("image_std", self.default_std))

    @property
    def resize_mode(self) -> str:
        return self.config.resize or self.default_resize

    @property
    def preprocessing(self) -> Preprocessing:
        mean, std = self.mean_std
        return Preprocessing(
            image_size=self.image_size,
            resize=self.resize_mode,  # type: ignore[arg-type]
            mean=mean,  # type: ignore[arg-type]
            std=std,  # type: ignore[arg-type]
            prompt_template=self.render_prompt("{instruction}", expand=False),
            image_tokens=self.tokens_per_camera,
        )

    @property
    def device(self) -> torch.device:
        return self.lm_head.weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.lm_head.weight.dtype

    # -- text -----------------------------------------------------------------------------------
    def render_prompt(self, instruction: str, *, expand: bool = True, n_images: int | None = None) -> str:
        """The prefix text for one instruction, one image block per schema camera (or ``n_images``)."""
        n = len(self.schema.cameras) if n_images is None else n_images
        if self.config.prompt is not None:
            text = self.config.prompt.format(images=self.image_placeholder * n, instruction=instruction)
        elif self.chat_template is not None:
            content: list[dict[str, Any]] = [{"type": "image"} for _ in range(n)]
            content.append({"type": "text", "text": instruction})
            text = self.tokenizer.apply_chat_template(
                [{"role": "user", "content": content}],
                chat_template=self.chat_template,
                tokenize=False,
                add_generation_prompt=True,
            )
        else:
            text = self.image_placeholder * n + instruction
        if expand:
            text = text.replace(self.image_placeholder, "\0").replace("\0", self.image_block())
        return text

    def token_ids(self, instruction: str) -> list[int]:
        """Token ids of one instruction's prefix (cached)."""
        ids = self._ids_cache.get(instruction)
        if ids is None:
            ids = list(
                self.tokenizer(self.render_prompt(instruction), add_special_tokens=self.add_special_tokens)[
                    "input_ids"
                ]
            )
            want = len(self.schema.cameras) * self.tokens_per_camera
            got = sum(i == self.image_token_id for i in ids)
            if got != want:
                raise ContractError(
                    f"the prompt for {instruction!r} has {got} image tokens, expected {want} "
                    f"({len(self.schema.cameras)} cameras x {self.tokens_per_camera})"
                )
            if len(self._ids_cache) >= _IDS_CACHE_MAX:
                self._ids_cache.clear()
            self._ids_cache[instruction] = ids
        return ids

    def tokenize(
        self, instructions: tuple[str, ...] | list[str], device: torch.device
    ) -> tuple[Tensor, Tensor]:
        """Padded (B, N) ids and (B, N) bool validity; right padding unless ``padding_side`` is "left"
        (StarVLA pads on the left: positions and causal attention see the same valid tokens either
        way, but a gather by position must know where the padding went)."""
        rows = [self.token_ids(s) for s in instructions]
        n = max(len(r) for r in rows)
        left = self.padding_side == "left"
        ids, valid = [], []
        for r in rows:
            pad = n - len(r)
            ids.append([self.pad_id] * pad + r if left else r + [self.pad_id] * pad)
            valid.append([False] * pad + [True] * len(r) if left else [True] * len(r) + [False] * pad)
        ids_t = torch.tensor(ids, dtype=torch.long)
        valid_t = torch.tensor(valid, dtype=torch.bool)
        return ids_t.to(device, non_blocking=True), valid_t.to(device, non_blocking=True)

    def position_ids(self, ids: Tensor, valid: Tensor, mask: Tensor) -> Tensor:
        """Position ids as the model computes them by default: (B, N), or (3, B, N) for M-RoPE.

        ``valid`` is the text padding mask, ``mask`` also has masked cameras' tokens False."""
        n = ids.shape[1]
        return (torch.arange(n, device=ids.device) + self.first_position).expand(ids.shape[0], n)

    def lm_position_ids(self, pos: Tensor) -> Tensor:
        """(B, T) text positions -> the layout the language model takes."""
        return pos

    # -- images ---------------------------------------------------------------------------------
    def camera_pixels(self, obs: Observation) -> tuple[Tensor, Tensor]:
        """(B, cams, 3, H, W) normalized pixels in the vision dtype and (B, cams) bool camera masks."""
        b, dev = obs.batch_size, self.device
        h, w = self.image_size
        mean_t, std_t = self._norm_tensors(dev)
        pixels, masks = [], []
        for cam in self.schema.cameras:
            allowed = cam.optional or self.config.allow_missing_cameras
            img = obs.images.get(cam.name)
            if img is None:
                if not allowed:
                    raise ContractError(
                        f"camera {cam.name!r} ({cam.key}) is missing and may not be masked "
                        "(mark it optional in the embodiment or set backbone.allow_missing_cameras)"
                    )
                x = torch.zeros(b, 3, h, w, device=dev)
                m = torch.zeros(b, dtype=torch.bool, device=dev)
            else:
                x = self.resize_camera(img.to(dev, non_blocking=True), (h, w))
                m = obs.image_masks.get(cam.name)
                if m is None:
                    m = torch.ones(b, dtype=torch.bool, device=dev)
                else:
                    m = m.to(dev, torch.bool)
                    if not allowed:
                        if not bool(m.all()):
                            raise ContractError(
                                f"camera {cam.name!r} ({cam.key}) is masked out for some samples but may not be "
                                "(mark it optional in the embodiment or set backbone.allow_missing_cameras)"
                            )
                    else:
                        x = x * m.view(-1, 1, 1, 1).to(x.dtype)
            if self.resize_mode == "processor":  # x holds uint8 values: the processor's fused normalize
                pixels.append((x - mean_t * 255.0) / (std_t * 255.0))
            else:
                pixels.append((x - mean_t) / std_t)
            masks.append(m)
        return torch.stack(pixels, 1).to(self.vision_dtype), torch.stack(masks, 1)

    def resize_camera(self, img: Tensor, size: tuple[int, int]) -> Tensor:
        """(B, 3, H, W) uint8 -> (B, 3, h, w) float: in [0, 1], or in 0..255 for ``resize: processor``
        (torchvision's resize of the uint8 image, rounded to uint8 as the HF image processors do)."""
        if self.resize_mode == "processor":
            from torchvision.transforms.v2 import InterpolationMode
            from torchvision.transforms.v2 import functional as tvF

            mode = (
                InterpolationMode.BICUBIC if self.interpolation == "bicubic" else InterpolationMode.BILINEAR
            )
            if tuple(img.shape[-2:]) != tuple(size):
                img = tvF.resize(img, list(size), interpolation=mode, antialias=True)
            return img.float()
        return resize_images(img, size, self.resize_mode, self.interpolation)

    def _norm_tensors(self, dev: torch.device) -> tuple[Tensor, Tensor]:
        """(1, 3, 1, 1) mean and std on ``dev``, made once per device (no host->device copy per call)."""
        cache: dict[str, tuple[Tensor, Tensor]] = self.__dict__.setdefault("_norm_cache", {})
        got = cache.get(str(dev))
        if got is None:
            mean, std = self.mean_std
            got = (
                torch.tensor(mean, device=dev).view(1, 3, 1, 1),
                torch.tensor(std, device=dev).view(1, 3, 1, 1),
            )
            cache[str(dev)] = got
        return got

    @property
    def vision_dtype(self) -> torch.dtype:
        return self.dtype

    def preprocess_images(self, obs: Observation) -> dict[str, Tensor]:
        """Camera name -> the normalized pixels ``encode`` feeds the vision tower (masks applied)."""
        pixels, _ = self.camera_pixels(obs)
        return {cam.name: pixels[:, i] for i, cam in enumerate(self.schema.cameras)}

    # -- forward (hook) -------------------------------------------------------------------------
    def forward_prefix(
        self,
        ids: Tensor,
        attention_mask: Tensor,
        position_ids: Tensor,
        pixels: Tensor,
        hidden_states: bool,
        cache: Any = None,
    ) -> Any:
        """Run the model on one prefix batch; returns a transformers output with
        ``last_hidden_state`` (and ``hidden_states`` when asked). ``cache``: a transformers cache to
        fill as well (the recorded K/V make it unnecessary; tests compare the two)."""
        raise NotImplementedError

    def accel_parts(self) -> dict[str, Any]:
        """The prefix forward (vision tower and LLM): not static, the prompt's length follows the
        instruction. Subclasses name finer parts."""
        from plug_vla.core.accel_parts import AccelPart

        return {
            "prefix": AccelPart(
                self, "forward_prefix", static=False, note="the prompt's length follows the instruction"
            )
        }

    # -- encode ---------------------------------------------------------------------------------
    def prefix_inputs(self, obs: Observation) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """(ids, valid, mask, position_ids, pixels) of one batch: text validity, token validity
        with masked cameras' image tokens False, and the normalized camera pixels."""
        pixels, cam_masks = self.camera_pixels(obs)
        ids, valid = self.tokenize(obs.instruction, self.device)
        is_img = ids == self.image_token_id
        cam_idx = ((is_img.long().cumsum(1) - 1).clamp_min(0) // self.tokens_per_camera).clamp_max(
            cam_masks.shape[1] - 1
        )
        mask = valid & (~is_img | torch.gather(cam_masks, 1, cam_idx))
        return ids, valid, mask, self.position_ids(ids, valid, mask), pixels

    def encode(self, obs: Observation, *, want_layer_kv: bool = False) -> Features:
        ids, valid, mask, pos, pixels = self.prefix_inputs(obs)
        token = _KV_RECORD.set({}) if want_layer_kv else None
        try:
            out = self.forward_prefix(ids, mask, pos, pixels, bool(self._expose))
            record = _KV_RECORD.get()
        finally:
            if token is not None:
                _KV_RECORD.reset(token)
        layers = tuple(out.hidden_states[i] for i in self._expose) if self._expose else ()
        layer_kv: tuple[tuple[Tensor, Tensor], ...] = ()
        cache = None
        if want_layer_kv:
            assert record is not None
            layer_kv = tuple(record[id(layer.self_attn)] for layer in self.language_model.layers)
            pos1d = pos if pos.ndim == 2 else pos.amax(0)
            next_pos = pos1d.masked_fill(~valid, -1).amax(1) + 1
            cache = PrefixCache(kv=layer_kv, mask=mask, next_pos=next_pos)
        return Features(
            tokens=out.last_hidden_state,
            mask=mask,
            layers=layers,
            layer_kv=layer_kv,
            lm=HFLanguageModel(self, cache, obs),
            cache=cache,
        )

    # -- VLM co-training -----------------------------------------------------------------------
    @property
    def causal_prefix(self) -> bool:
        """Whether ``forward_prefix`` attends causally (a next-token loss must not see the answer)."""
        return True

    def vlm_loss(self, images: Tensor, prompts: list[str], answers: list[str]) -> Tensor:
        """Next-token cross-entropy on each answer after ``render_prompt(prompt)`` with one image.

        StarVLA's VLM co-training (``vlm_data``, ``loss_scale.vlm``): the same vision tower, LLM and
        LM head as the action prefix, on image+text pairs; the answer ends with the tokenizer's end
        token, and only answer tokens count.
        """
        if not self.causal_prefix:
            raise ConfigError(
                f"{type(self).__name__}: VLM co-training needs a causal prefix; this configuration "
                "attends bidirectionally, so the loss would see the answer"
            )
        if not len(prompts) == len(answers) == images.shape[0]:
            raise ContractError(
                f"VLM batch: {images.shape[0]} images, {len(prompts)} prompts, {len(answers)} answers"
            )
        dev = self.device
        mean, std = self.mean_std
        x = resize_images(images.to(dev), self.image_size, self.resize_mode, self.interpolation)
        x = (x - torch.tensor(mean, device=dev).view(1, 3, 1, 1)) / torch.tensor(std, device=dev).view(
            1, 3, 1, 1
        )
        pixels = x[:, None].to(self.vision_dtype)  # (B, 1 image, 3, H, W)
        end = self.tokenizer.eos_token or ""
        rows, labels = [], []
        for prompt, answer in zip(prompts, answers, strict=True):
            pre = list(
                self.tokenizer(
                    self.render_prompt(prompt, n_images=1), add_special_tokens=self.add_special_tokens
                )["input_ids"]
            )
            ans = list(self.tokenizer(answer + end, add_special_tokens=False)["input_ids"])
            if self.image_token_id in ans:
                raise ContractError(f"VLM answer {answer[:40]!r} contains the image token")
            rows.append(pre + ans)
            labels.append([False] * len(pre) + [True] * len(ans))
        n = max(len(r) for r in rows)
        ids = torch.tensor([r + [self.pad_id] * (n - len(r)) for r in rows], dtype=torch.long, device=dev)
        valid = torch.tensor([[True] * len(r) + [False] * (n - len(r)) for r in rows], device=dev)
        is_label = torch.tensor([lab + [False] * (n - len(lab)) for lab in labels], device=dev)
        out = self.forward_prefix(ids, valid, self.position_ids(ids, valid, valid), pixels, False)
        logits = self.lm_head(out.last_hidden_state[:, :-1]).float()
        target = ids[:, 1:].masked_fill(~is_label[:, 1:], -100)
        return F.cross_entropy(logits.reshape(-1, logits.shape[-1]), target.reshape(-1), ignore_index=-100)

    # -- assets ---------------------------------------------------------------------------------
    def save_assets(self, path: Path) -> None:
        """HF config (with the kept layer count), tokenizer with its chat template, processor files."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self.vlm.config.save_pretrained(path)
        if self.chat_template is not None:
            self.tokenizer.chat_template = self.chat_template
        self.tokenizer.save_pretrained(path)
        for name, content in self.processor_files.items():
            if content:
                (path / name).write_text(json.dumps(content, indent=2))


def _drop_tied(module: HFVLMBackbone, state: dict[str, Any], prefix: str, _meta: Any) -> None:
    for alias in module.tied_aliases():
        state.pop(prefix + alias, None)


def _fill_tied(module: HFVLMBackbone, state: dict[str, Any], prefix: str, *_: Any) -> None:
    for alias, name in module.tied_aliases().items():
        if prefix + alias not in state and prefix + name in state:
            state[prefix + alias] = state[prefix + name]


def preset_param_counts_for(cls: type[HFVLMBackbone]) -> dict[str, tuple[int, int, str]]:
    """Every published-size preset of ``cls`` built on the meta device: name -> (built, published, source)."""
    out = {}
    for name, (published, source) in cls.PUBLISHED.items():
        hf = cls.preset_config(name)
        config_class, model_class = cls.hf_classes(cls.model_types[0])
        out[name] = (meta_param_count(model_class, config_class, hf), published, source)
    return out


def check_divisible(name: str, size: tuple[int, int], factor: int) -> None:
    if size[0] % factor or size[1] % factor:
        raise ConfigError(f"backbone.image_size: {name} needs multiples of {factor}, got {size}")
