"""A timm vision tower plus a small from-scratch transformers text encoder, joined by FiLM.

Every camera goes through one shared timm feature extractor; the last feature map becomes tokens
(flattened H*W, projected to ``feature_dim``, plus learned 2D position and per-camera embeddings).
The instruction goes through a tiny ``BertModel`` (random init) whose tokenizer is a word-level
``tokenizers`` model built locally from the dataset's task strings, so nothing is downloaded.

FiLM (OpenVLA-OFT's FiLM variant, here on CNN stages): the masked-mean instruction embedding gives a
per-channel scale and shift for every feature stage of the vision tower. Without it, vision
features are computed blind to the instruction and a head has to untangle "which cube" from a
language-agnostic image code; with it, the vision tower can look for the named object itself.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

import timm
import torch
import torch.nn.functional as F
from timm.data import resolve_data_config
from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors
from torch import Tensor, nn
from transformers import BertConfig, BertModel, PreTrainedTokenizerFast

from plug_vla.backbones.base import Backbone, Preprocessing
from plug_vla.core.contracts import Features, Observation, Schema

SPECIAL_TOKENS: tuple[str, ...] = ("[PAD]", "[UNK]", "[CLS]", "[SEP]")
# Words every instruction vocabulary starts with, so an unseen colour/object at deploy time is
# still a known token when it is in this list (the dataset's tasks are added by ``fit_text``).
BASE_WORDS: tuple[str, ...] = (
    "pick", "up", "put", "place", "push", "open", "close", "lift", "move", "grasp", "the", "a", "an",
    "on", "in", "into", "to", "of", "and", "left", "right", "top", "bottom", "front", "back",
    "red", "blue", "green", "yellow", "black", "white", "orange", "purple", "cube", "block", "ball",
    "bowl", "plate", "box", "drawer", "object", ".", ",",
)  # fmt: skip

TOKENIZER_DIR = "tokenizer"
TEXT_CONFIG_FILE = "text_config.json"
META_FILE = "timm_backbone.json"

PRESETS: dict[str, dict[str, Any]] = {
    # Unit tests: a 0.1M-parameter timm test net at 32 px, one text layer.
    "tiny": dict(
        model="test_resnet", image_size=32, feature_stage=3, feature_dim=32,
        text_layers=1, text_width=32, text_heads=2, max_text_len=12,
    ),
    # README demo, trained from scratch on a 2-core CPU: timm's 0.12M-parameter test ConvNeXt cut
    # after its third stage (stride 16: 6x6 tokens per 96 px camera, 48 channels) is ~5x cheaper per
    # step than a ResNet-10-T and uses LayerNorm (no BatchNorm train/eval gap). On the synthetic
    # pick proxy (bench/proxy_pick.py, 60 episodes) it generalised to unseen scenes where the test
    # ByobNet / ResNet-10-T memorised them, and the +-4 px random shift sped that up (600 steps:
    # val L1 0.046 vs 0.082, right cube 98% vs 89%).
    "demo": dict(
        model="test_convnext", image_size=96, feature_stage=2, feature_dim=128,
        text_layers=2, text_width=64, text_heads=4, max_text_len=16, random_shift=4,
    ),
    # A stronger option when a GPU or more CPU time is available.
    "resnet18": dict(
        model="resnet18", image_size=128, feature_stage=3, feature_dim=256,
        text_layers=2, text_width=128, text_heads=4, max_text_len=24,
    ),
}  # fmt: skip


@dataclass
class TimmBackboneConfig:
    """``preset`` fills in fields the recipe leaves at their defaults (explicit keys win)."""

    preset: str | None = None
    model: str = "test_convnext"  # any timm model name with features_only support
    # LOCAL weights only: a .safetensors/.pth file or a folder in timm's layout (config.json +
    # model.safetensors). Ignored when the backbone is rebuilt from a policy directory.
    pretrained: str | None = None
    model_kwargs: dict[str, Any] = field(default_factory=dict)  # extra timm.create_model kwargs
    image_size: int = 96  # square input of the vision tower (cameras are resized to it)
    # Last feature stage used (index into timm's feature_info; None = the model's last stage).
    # Earlier stages give finer token grids and skip the deepest (costly, coarse) layers.
    feature_stage: int | None = 2
    feature_dim: int = 128
    text_layers: int = 2
    text_width: int = 64
    text_heads: int = 4
    max_text_len: int = 16  # tokens incl. [CLS]/[SEP]; longer instructions are truncated
    vocab: tuple[str, ...] = BASE_WORDS  # initial words; fit_text() adds the dataset's
    film: bool = True  # instruction-conditioned scale/shift on every vision stage
    # FiLM on the stem's output too (the first, near-linear colour/texture features), so the
    # instruction can gate colour-selective channels before any stage has learnt to be invariant
    # (nets whose first feature stage is the stem, like ResNets' act1, get nothing added)
    film_stem: bool = False
    # DrQ / diffusion-policy style random shift: replicate-pad by this many pixels (at image_size)
    # and crop back at a random offset, per image, in training mode only. 0 disables it; None (unset)
    # takes the preset's value, else 0, so an explicit 0 also switches a preset's shift off.
    random_shift: int | None = None
    freeze: list[str] = field(default_factory=list)  # fnmatch patterns, e.g. ["vision.*"]

    def __post_init__(self) -> None:
        """Resolve ``preset``: its values replace fields still at their default (explicit keys win;
        an explicit value equal to the default is indistinguishable from none and loses)."""
        if self.preset is not None:
            if self.preset not in PRESETS:
                raise ValueError(
                    f"unknown TimmBackbone preset {self.preset!r}; presets: {', '.join(PRESETS)}"
                )
            defaults = {f.name: f for f in fields(self)}
            for key, value in PRESETS[self.preset].items():
                f = defaults[key]
                default = f.default_factory() if f.default_factory is not MISSING else f.default
                if getattr(self, key) == default:
                    setattr(self, key, value)
        if self.random_shift is None:
            self.random_shift = 0
        if self.random_shift < 0:
            raise ValueError(f"random_shift must be >= 0, got {self.random_shift}")


def _word_level_tokenizer(words: Sequence[str], max_len: int) -> PreTrainedTokenizerFast:
    """Lower-casing word-level tokenizer: [CLS] words [SEP], unknown words -> [UNK]."""
    vocab = {t: i for i, t in enumerate(SPECIAL_TOKENS)}
    for w in words:
        vocab.setdefault(w, len(vocab))
    tok = Tokenizer(models.WordLevel(vocab, unk_token="[UNK]"))
    tok.normalizer = _normalizer()
    tok.pre_tokenizer = pre_tokenizers.BertPreTokenizer()
    tok.post_processor = processors.TemplateProcessing(
        single="[CLS] $A [SEP]", special_tokens=[("[CLS]", vocab["[CLS]"]), ("[SEP]", vocab["[SEP]"])]
    )
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token="[PAD]",
        unk_token="[UNK]",
        cls_token="[CLS]",
        sep_token="[SEP]",
        model_max_length=max_len,
    )


def _normalizer() -> normalizers.Normalizer:
    return normalizers.Sequence([normalizers.NFD(), normalizers.Lowercase(), normalizers.StripAccents()])


def split_words(text: str) -> list[str]:
    """The words the tokenizer sees in ``text`` (same normalization and pre-tokenization)."""
    norm = _normalizer().normalize_str(text)
    return [w for w, _ in pre_tokenizers.BertPreTokenizer().pre_tokenize_str(norm)]


def _stage_modules(net: nn.Module) -> list[nn.Module]:
    """The modules whose outputs are timm's feature stages, for any features_only wrapper."""
    return_layers = getattr(net, "return_layers", None)
    if isinstance(return_layers, dict) and return_layers:  # FeatureListNet / FeatureDictNet
        return [net[name] for name in return_layers]  # type: ignore[index]
    root = getattr(net, "model", net)  # FeatureGetterNet wraps the full model (ViTs)
    out = []
    for name in net.feature_info.module_name():  # type: ignore[union-attr]
        for cand in (name, name.replace(".", "_")):
            try:
                out.append(root.get_submodule(cand))
                break
            except AttributeError:
                continue
        else:
            raise ValueError(f"FiLM: cannot find feature module {name!r} in {type(net).__name__}")
    return out


def random_shift(x: Tensor, pad: int) -> Tensor:
    """Replicate-pad by ``pad`` and crop back at an independent random integer offset per image."""
    b, _, h, w = x.shape
    padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    dy = torch.randint(0, 2 * pad + 1, (b, 1), device=x.device)
    dx = torch.randint(0, 2 * pad + 1, (b, 1), device=x.device)
    rows = (torch.arange(h, device=x.device).unsqueeze(0) + dy)[:, None, :, None]  # (B, 1, h, 1)
    cols = (torch.arange(w, device=x.device).unsqueeze(0) + dx)[:, None, None, :]  # (B, 1, 1, w)
    bidx = torch.arange(b, device=x.device)[:, None, None, None]
    cidx = torch.arange(x.shape[1], device=x.device)[None, :, None, None]
    return padded[bidx, cidx, rows, cols]


def sincos_2d(gh: int, gw: int, dim: int) -> Tensor:
    """Fixed 2D sine-cosine position codes (1, gh*gw, dim), as MAE initialises its grid."""
    quarter = max(dim // 4, 1)
    omega = 1.0 / (10000.0 ** (torch.arange(quarter, dtype=torch.float32) / quarter))
    yy, xx = torch.meshgrid(
        torch.arange(gh, dtype=torch.float32), torch.arange(gw, dtype=torch.float32), indexing="ij"
    )
    parts = []
    for pos in (yy.reshape(-1), xx.reshape(-1)):
        ang = pos[:, None] * omega[None]
        parts += [ang.sin(), ang.cos()]
    emb = torch.cat(parts, dim=1)
    if emb.shape[1] < dim:
        emb = F.pad(emb, (0, dim - emb.shape[1]))
    return emb[:, :dim].unsqueeze(0)


class FiLM(nn.Module):
    """Instruction -> per-channel (1 + gamma, beta) for one vision stage, applied by a forward hook.

    The hook is a bound method of this module, so ``copy.deepcopy`` (EMA copies) re-binds it to the
    copy. Zero-initialised: training starts from the unconditioned tower.
    """

    def __init__(self, cond_dim: int, channels: int) -> None:
        super().__init__()
        self.channels = channels
        self.proj = nn.Linear(cond_dim, 2 * channels)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)
        self.scale_shift: tuple[Tensor, Tensor] | None = None  # set around one vision forward

    def condition(self, cond: Tensor, repeats: int) -> None:
        gamma, beta = self.proj(cond).chunk(2, dim=-1)
        self.scale_shift = (gamma.repeat(repeats, 1), beta.repeat(repeats, 1))

    def hook(self, _module: nn.Module, _inputs: Any, out: Any) -> Any:
        if self.scale_shift is None:
            return out
        if not isinstance(out, Tensor):
            raise TypeError(f"FiLM: the hooked stage returns {type(out).__name__}, not a tensor")
        gamma, beta = self.scale_shift  # (B', C)
        c = self.channels
        if out.ndim == 4 and out.shape[1] == c:  # NCHW
            return out * (1.0 + gamma[:, :, None, None]) + beta[:, :, None, None]
        if out.shape[-1] == c:  # NHWC maps or (B, L, C) ViT tokens
            shape = (out.shape[0],) + (1,) * (out.ndim - 2) + (c,)
            return out * (1.0 + gamma.view(shape)) + beta.view(shape)
        raise ValueError(f"FiLM: stage output {tuple(out.shape)} has no {c}-channel axis")


class TimmBackbone(Backbone):
    """Shared timm vision tower over all cameras + tiny BERT over the instruction, FiLM-joined.

    Prefix layout: for each schema camera ``image_tokens`` tokens (masked out where the camera is
    missing or its mask is False), then ``max_text_len`` text tokens (padding masked out).
    """

    Config: ClassVar[type] = TimmBackboneConfig
    has_language_model: ClassVar[bool] = False
    supports_layer_kv: ClassVar[bool] = False
    needs_text_fit: ClassVar[bool] = True  # call fit_text(dataset task strings) before training

    def __init__(self, config: TimmBackboneConfig, schema: Schema, assets: Path | None = None) -> None:
        super().__init__(config, schema, assets)
        self.cameras: tuple[str, ...] = schema.camera_names
        if not self.cameras:
            raise ValueError("TimmBackbone needs at least one camera in the schema")

        # -- vision ---------------------------------------------------------------------------
        kwargs: dict[str, Any] = dict(config.model_kwargs)
        if config.feature_stage is not None:
            kwargs["out_indices"] = tuple(range(config.feature_stage + 1))
        load_weights = assets is None and config.pretrained is not None
        if load_weights:
            kwargs.update(pretrained=True, pretrained_cfg_overlay=self._weights_overlay(config.pretrained))
        self.vision = timm.create_model(config.model, features_only=True, **kwargs)
        self._stage_channels: list[int] = list(self.vision.feature_info.channels())
        data_cfg = resolve_data_config({}, model=self.vision)
        self._mean = tuple(float(v) for v in data_cfg.get("mean", (0.5, 0.5, 0.5)))
        self._std = tuple(float(v) for v in data_cfg.get("std", (0.5, 0.5, 0.5)))
        c_last, (gh, gw), self._channels_last = self._probe_grid(config.image_size)
        self.grid: tuple[int, int] = (gh, gw)

        d = config.feature_dim
        self.image_proj = nn.Linear(c_last, d)
        self.pos_embed = nn.Parameter(sincos_2d(gh, gw, d) * 0.1)  # learnable, starts as a fixed grid code
        self.camera_embed = nn.Parameter(torch.randn(len(self.cameras), 1, d) * 0.02)

        # -- text -----------------------------------------------------------------------------
        if assets is not None:
            assets = Path(assets)
            self.tokenizer = PreTrainedTokenizerFast.from_pretrained(str(assets / TOKENIZER_DIR))
            text_cfg = BertConfig.from_json_file(str(assets / TEXT_CONFIG_FILE))
        else:
            self.tokenizer = _word_level_tokenizer(config.vocab, config.max_text_len)
            text_cfg = BertConfig(
                vocab_size=len(self.tokenizer),
                hidden_size=config.text_width,
                num_hidden_layers=config.text_layers,
                num_attention_heads=config.text_heads,
                intermediate_size=4 * config.text_width,
                max_position_embeddings=config.max_text_len,
                type_vocab_size=1,
                pad_token_id=self.tokenizer.pad_token_id,
                hidden_dropout_prob=0.0,
                attention_probs_dropout_prob=0.0,
            )
        self.max_text_len = int(text_cfg.max_position_embeddings)
        self.text = BertModel(text_cfg, add_pooling_layer=False)
        self.text_proj = nn.Linear(text_cfg.hidden_size, d)
        self.text_type_embed = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.out_norm = nn.LayerNorm(d)
        self._token_cache: dict[str, tuple[Tensor, Tensor]] = {}

        # -- FiLM ----------------------------------------------------------------------------
        self.film: nn.ModuleList | None = None
        if config.film:
            self.film = nn.ModuleList(FiLM(text_cfg.hidden_size, c) for c in self._stage_channels)
            for film, mod in zip(self.film, _stage_modules(self.vision), strict=True):
                mod.register_forward_hook(film.hook)
            stem = self._stem() if config.film_stem else None
            if stem is not None:  # appended: film.0..n-1 stay the stages' (older policies load)
                self.film.append(FiLM(text_cfg.hidden_size, stem[1]))
                stem[0].register_forward_hook(self.film[-1].hook)
        elif config.film_stem:
            raise ValueError("backbone.film_stem needs backbone.film: true")

        if config.freeze:
            self.freeze(config.freeze)

    # -- construction helpers ---------------------------------------------------------------------
    @staticmethod
    def _weights_overlay(pretrained: str) -> dict[str, Any]:
        """timm's own loader, pointed at a local file or folder (never a hub id)."""
        path = Path(pretrained).expanduser()
        if path.is_dir():
            return dict(source="local-dir", file=str(path), hf_hub_id=None, url=None)
        if path.is_file():
            return dict(source="", file=str(path), hf_hub_id=None, url=None)
        raise FileNotFoundError(f"TimmBackbone.pretrained: no local weights at {pretrained!r}")

    def _stem(self) -> tuple[nn.Module, int] | None:
        """The stem's last module (timm names it ``stem*``) and its output channels; None when the
        first feature stage is the stem itself (ResNets' ``act1``), which FiLM already conditions."""
        stems = [m for n, m in self.vision.named_children() if n.startswith("stem")]
        root = getattr(self.vision, "model", None)
        if not stems and root is not None and hasattr(root, "stem"):
            stems = [root.stem]
        if not stems:
            first = self.vision.feature_info.module_name()[0]  # type: ignore[union-attr]
            if "." not in first and not first.startswith(("layer", "stage", "block")):
                return None
            raise ValueError(
                f"backbone.film_stem: {self.config.model} has no stem module (children named stem*) and its "
                f"first feature stage {first!r} is not one"
            )
        for m in reversed(list(stems[-1].modules())):  # a norm's width, else a conv's output width
            for attr in ("normalized_shape", "num_features", "out_channels"):
                v = getattr(m, attr, None)
                if v is not None:
                    return stems[-1], int(v[0] if isinstance(v, tuple | list) else v)
        raise ValueError(f"backbone.film_stem: cannot tell the channel count of {self.config.model}'s stem")

    @torch.no_grad()
    def _probe_grid(self, size: int) -> tuple[int, tuple[int, int], bool]:
        """Channels, grid and layout (NCHW vs NHWC) of the last feature map at ``size``."""
        was_training = self.vision.training
        self.vision.eval()
        feat = self.vision(torch.zeros(1, 3, size, size))[-1]
        self.vision.train(was_training)
        c = self._stage_channels[-1]
        if feat.ndim != 4:
            raise ValueError(f"{self.config.model}: expected a 4-D feature map, got {tuple(feat.shape)}")
        if feat.shape[1] == c:
            return c, (int(feat.shape[2]), int(feat.shape[3])), False
        if feat.shape[-1] == c:
            return c, (int(feat.shape[1]), int(feat.shape[2])), True
        raise ValueError(f"{self.config.model}: feature map {tuple(feat.shape)} does not carry {c} channels")

    # -- declarations -------------------------------------------------------------------------
    @property
    def feature_dim(self) -> int:
        return int(self.config.feature_dim)

    @property
    def preprocessing(self) -> Preprocessing:
        s = int(self.config.image_size)
        return Preprocessing(
            image_size=(s, s), mean=self._mean, std=self._std, image_tokens=self.tokens_per_camera
        )

    @property
    def tokens_per_camera(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def num_tokens(self) -> int:
        return len(self.cameras) * self.tokens_per_camera + self.max_text_len

    # -- text ---------------------------------------------------------------------------------
    def fit_text(self, instructions: Sequence[str]) -> int:
        """Add the words of the dataset's task strings to the vocabulary; returns how many were new.

        Existing ids keep their rows (new rows are appended), so calling this on a trained model only
        adds embeddings. Call it before the optimizer is built.
        """
        vocab = self.tokenizer.get_vocab()
        new = []
        for text in instructions:
            for w in split_words(text):
                if w not in vocab and w not in new:
                    new.append(w)
        if not new:
            return 0
        words = sorted(vocab, key=vocab.get)[len(SPECIAL_TOKENS) :] + new
        self.tokenizer = _word_level_tokenizer(words, self.max_text_len)
        old = self.text.get_input_embeddings()
        emb = nn.Embedding(len(self.tokenizer), old.embedding_dim, padding_idx=old.padding_idx)
        emb.to(device=old.weight.device, dtype=old.weight.dtype)
        with torch.no_grad():
            nn.init.normal_(emb.weight, std=self.text.config.initializer_range)
            emb.weight[: old.num_embeddings] = old.weight
        self.text.set_input_embeddings(emb)
        self.text.config.vocab_size = len(self.tokenizer)
        self._token_cache.clear()
        return len(new)

    def tokenize(self, instructions: Sequence[str], device: torch.device | str) -> tuple[Tensor, Tensor]:
        """(U, L) ids and bool mask for the given strings, padded to ``max_text_len`` (cached)."""
        missing = [s for s in dict.fromkeys(instructions) if s not in self._token_cache]
        if missing:
            enc = self.tokenizer(
                missing,
                padding="max_length",
                truncation=True,
                max_length=self.max_text_len,
                return_tensors="pt",
            )
            if len(self._token_cache) > 4096:
                self._token_cache.clear()
            for i, s in enumerate(missing):
                self._token_cache[s] = (enc["input_ids"][i], enc["attention_mask"][i].bool())
        ids = torch.stack([self._token_cache[s][0] for s in instructions]).to(device)
        mask = torch.stack([self._token_cache[s][1] for s in instructions]).to(device)
        return ids, mask

    def encode_text(self, instructions: Sequence[str], device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
        """Per-token text states (B, L, W), their mask (B, L) and the pooled embedding (B, W).

        Only distinct instructions run through the text model (a batch usually holds a handful).
        """
        unique = list(dict.fromkeys(instructions))
        index = {s: i for i, s in enumerate(unique)}
        inverse = torch.tensor([index[s] for s in instructions], device=device)
        ids, mask = self.tokenize(unique, device)
        hidden = self.text(input_ids=ids, attention_mask=mask.long()).last_hidden_state
        m = mask.unsqueeze(-1).to(hidden.dtype)
        pooled = (hidden * m).sum(1) / m.sum(1).clamp_min(1.0)
        return hidden[inverse], mask[inverse], pooled[inverse]

    def accel_parts(self) -> dict[str, Any]:
        """The vision tower (FiLM hooks inside) and the text model: fixed image size, text padded
        to ``max_text_len``, so both are static for a given batch."""
        from plug_vla.core.accel_parts import AccelPart

        return {
            "vision": AccelPart(self.vision, "forward", static=True),
            "text": AccelPart(self.text, "forward", static=True),
        }

    # -- work ---------------------------------------------------------------------------------
    def encode(self, obs: Observation, *, want_layer_kv: bool = False) -> Features:
        b, device = obs.batch_size, obs.device
        dtype = self.image_proj.weight.dtype
        text_h, text_mask, pooled = self.encode_text(obs.instruction, device)

        images = self.preprocess_images(obs)
        present = [c for c in self.cameras if c in images]
        n_img = self.tokens_per_camera
        per_cam: dict[str, Tensor] = {}
        if present:
            x = torch.cat([images[c] for c in present]).to(dtype)  # cameras stacked on the batch axis
            if self.training and self.config.random_shift > 0:
                x = random_shift(x, self.config.random_shift)
            films = list(self.film) if self.film is not None else []
            for film in films:
                film.condition(pooled.to(dtype), len(present))
            try:
                fmap = self.vision(x)[-1]
            finally:
                for film in films:
                    film.scale_shift = None
            if self._channels_last:
                fmap = fmap.permute(0, 3, 1, 2)
            tok = self.image_proj(fmap.flatten(2).transpose(1, 2)) + self.pos_embed  # (P*B, grid, C)
            per_cam = dict(zip(present, tok.view(len(present), b, n_img, -1).unbind(0), strict=True))
        cam_tokens, cam_masks = [], []
        for i, c in enumerate(self.cameras):
            if c in per_cam:
                cam_tokens.append(per_cam[c] + self.camera_embed[i])
                m = obs.image_masks.get(c)
                m = torch.ones(b, dtype=torch.bool, device=device) if m is None else m.to(device, torch.bool)
            else:  # camera absent from this batch: keep the token layout, mask it out
                cam_tokens.append(torch.zeros(b, n_img, self.feature_dim, device=device, dtype=dtype))
                m = torch.zeros(b, dtype=torch.bool, device=device)
            cam_masks.append(m.unsqueeze(1).expand(b, n_img))
        text_tok = self.text_proj(text_h.to(dtype)) + self.text_type_embed
        tokens = torch.cat([*cam_tokens, text_tok], dim=1)
        mask = torch.cat([*cam_masks, text_mask], dim=1)
        return Features(tokens=self.out_norm(tokens), mask=mask)

    # -- assets -------------------------------------------------------------------------------
    def save_assets(self, path: Path) -> None:
        """Tokenizer + text-model config (+ a small meta file) so ``assets=path`` rebuilds exactly."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self.tokenizer.save_pretrained(str(path / TOKENIZER_DIR))
        self.text.config.to_json_file(str(path / TEXT_CONFIG_FILE))
        meta = {f.name: getattr(self.config, f.name) for f in fields(self.config)}
        meta.update(vocab=list(meta["vocab"]), grid=list(self.grid), vocab_size=len(self.tokenizer))
        (path / META_FILE).write_text(json.dumps(meta, indent=2, default=str))
