"""The backbone contract: images + instruction in, prefix features out.

Every backbone declares its own preprocessing (image size, resize or pad, normalization, prompt
template, image tokens per camera) so embodiments and heads never hard-code it. Images arrive as
uint8 on the model's device and are resized/normalized here, on that device.
"""

from __future__ import annotations

import fnmatch
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from plug_vla.core.contracts import Features, Observation, Schema


@dataclass(frozen=True)
class Preprocessing:
    image_size: tuple[int, int]  # (H, W) the vision tower sees
    resize: Literal["resize", "pad"] = "resize"  # "pad" keeps the aspect ratio (openpi's resize_with_pad)
    mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    prompt_template: str = "{instruction}"
    image_tokens: int = 0  # tokens per camera in the prefix


def resize_uint8(images: Tensor, size: tuple[int, int], mode: str = "resize") -> Tensor:
    """(B, 3, H, W) uint8 -> (B, 3, h, w) float in [0, 1], on the images' device."""
    x = images.float().div_(255.0)
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if mode == "pad":
        h, w = x.shape[-2:]
        scale = min(size[0] / h, size[1] / w)
        nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
        x = F.interpolate(x, size=(nh, nw), mode="bilinear", align_corners=False, antialias=True)
        ph, pw = size[0] - nh, size[1] - nw
        return F.pad(x, (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2), value=0.0)
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)


class Backbone(nn.Module):
    """Base class: subclasses set ``Config`` and implement ``encode``.

    Constructed as ``cls(config, schema, assets=None)``. ``assets`` is the backbone's folder inside
    a saved policy directory (tokenizer, processor, HF config): when given, the architecture is
    rebuilt from it with random init and the weights come from the policy's safetensors, so a
    policy directory never needs the original pretrained folder.
    """

    Config: ClassVar[type]
    has_language_model: ClassVar[bool] = False
    supports_layer_kv: ClassVar[bool] = False  # can expose per-layer prefix K/V (pi0/SmolVLA experts)

    def __init__(self, config: Any, schema: Schema, assets: Path | None = None) -> None:
        super().__init__()
        self.config = config
        self.schema = schema

    # -- declarations ----------------------------------------------------------------------
    @property
    def feature_dim(self) -> int:
        raise NotImplementedError

    @property
    def preprocessing(self) -> Preprocessing:
        raise NotImplementedError

    def num_layers_exposed(self) -> int:
        return 0

    # -- work --------------------------------------------------------------------------------
    def encode(self, obs: Observation, *, want_layer_kv: bool = False) -> Features:
        raise NotImplementedError

    def accel_parts(self) -> dict[str, Any]:
        """The methods ``encode`` runs that the generic fast path may compile in place, as
        ``plug_vla.core.accel_parts.AccelPart`` by name; default: the child modules, not static."""
        from plug_vla.core.accel_parts import child_parts

        return child_parts(self)

    def preprocess_images(self, obs: Observation) -> dict[str, Tensor]:
        """uint8 camera images -> normalized float tensors at the backbone's size, masks applied."""
        p = self.preprocessing
        mean = torch.tensor(p.mean, device=obs.device).view(1, 3, 1, 1)
        std = torch.tensor(p.std, device=obs.device).view(1, 3, 1, 1)
        out = {}
        for name in self.schema.camera_names:
            img = obs.images.get(name)
            if img is None:
                continue
            x = (resize_uint8(img, p.image_size, p.resize) - mean) / std
            m = obs.image_masks.get(name)
            if m is not None:
                x = x * m.view(-1, 1, 1, 1).to(x.dtype)
            out[name] = x
        return out

    def vlm_loss(self, images: Tensor, prompts: list[str], answers: list[str]) -> Tensor:
        """Next-token cross-entropy on ``answers`` given one image and a prompt each (VLM co-training,
        ``data.vlm``). Only backbones with a causal language model implement it."""
        from plug_vla.core.config import ConfigError

        raise ConfigError(
            f"backbone {type(self).__name__} has no causal language model to co-train on image+text data "
            "(data.vlm); drop data.vlm.path or pick a VLM backbone"
        )

    # -- assets saved inside a policy directory ------------------------------------------------
    def save_assets(self, path: Path) -> None:
        """Write what is needed to rebuild this backbone without its pretrained folder."""

    # -- training conveniences ---------------------------------------------------------------
    def freeze(self, patterns: list[str] | tuple[str, ...]) -> int:
        """Freeze parameters whose name matches any fnmatch pattern; returns how many tensors froze."""
        n = 0
        for name, p in self.named_parameters():
            if any(fnmatch.fnmatchcase(name, pat) for pat in patterns):
                p.requires_grad_(False)
                n += 1
        return n
