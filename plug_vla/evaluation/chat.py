"""The backbone as a VLM: text answers from its own language model (``plug-vla chat``).

The first check of the Embodied-R1.5 guide ("does the VLM inference run?") before any action is
trained: the question and images go through the model's transformers processor and chat template,
and the answer is the model's own ``generate``. Nothing here re-implements a forward pass.

Two sources:

- a local Hugging Face folder of a supported VLM (config.json, weights, processor files): the
  model class the matching backbone builds (``hf_classes``) and ``AutoProcessor``, both
  ``local_files_only``;
- anything ``plug_vla.compose.load`` takes (policy directory, checkpoint, run directory) whose
  backbone is a transformers VLM: its ``vlm`` module (the full ``*ForConditionalGeneration``, LM
  head included). Its processor is ``AutoProcessor`` on the saved backbone assets when they hold
  processor files (a policy built from a pretrained folder), else the family's transformers
  processor class configured from the backbone (random-init presets with the stand-in tokenizer).

Embodied-R1.5 writes structured answers inside ``<answer>...</answer>``; a pointing answer is JSON
with ``point_2d`` in [0, 1000] of the image, whatever its resolution (the guide's words):
``parse_points`` turns those into pixel coordinates.
"""

from __future__ import annotations

import fnmatch
import json
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from plug_vla.backbones.hf_vlm import HFVLMBackbone
from plug_vla.core.config import ConfigError
from plug_vla.core.registry import BACKBONES

POINT_SCALE = 1000.0  # Embodied-R1.5's normalized coordinate range


@dataclass
class ChatModel:
    """A generation-ready VLM: the transformers model, its processor, and what the user should know."""

    model: Any
    processor: Any
    source: str  # "hf" (a Hugging Face folder) or "policy"
    family: str
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class Point:
    """One ``point_2d`` of an answer: the model's [0, 1000] numbers and the pixel they name."""

    norm: tuple[float, float]
    pixel: tuple[float, float]
    depth: float | None = None


def vlm_backbones() -> dict[str, type[HFVLMBackbone]]:
    """config.json ``model_type`` -> the registered backbone class that builds it."""
    out: dict[str, type[HFVLMBackbone]] = {}
    for name in BACKBONES.names():
        try:
            cls = BACKBONES.get(name)
        except Exception:  # a broken plugin is reported by `plug-vla list`, not here
            continue
        if isinstance(cls, type) and issubclass(cls, HFVLMBackbone):
            for mt in cls.model_types:
                out.setdefault(mt, cls)
    return out


def _pick_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: CUDA is not available on this machine")
    return dev


def _pick_dtype(dtype: str, device: torch.device) -> torch.dtype | None:
    """None keeps the weights' dtype; "auto" is bfloat16 on a GPU, float32 on the CPU."""
    if dtype == "keep":
        return None
    if dtype == "auto":
        return torch.bfloat16 if device.type == "cuda" else torch.float32
    return {"float32": torch.float32, "bfloat16": torch.bfloat16}[dtype]


def is_hf_folder(path: Path) -> bool:
    """A Hugging Face model folder: config.json with a ``model_type`` (a policy's has components)."""
    cfg = path / "config.json"
    if not (path.is_dir() and cfg.is_file()) or (path / "manifest.json").is_file():
        return False
    try:
        return "model_type" in json.loads(cfg.read_text())
    except (OSError, json.JSONDecodeError):
        return False


def _processor_error(e: Exception, where: Path) -> ConfigError:
    if isinstance(e, ImportError):  # e.g. SmolVLM's processor needs num2words
        return ConfigError(f"{where}: the model's transformers processor needs a missing package: {e}")
    return ConfigError(
        f"{where}: no transformers processor could be loaded ({type(e).__name__}: {e}); the folder needs "
        "the processor files of the model (preprocessor_config.json or processor_config.json)"
    )


def load_hf_folder(path: Path, device: torch.device, dtype: torch.dtype | None) -> ChatModel:
    """A local Hugging Face VLM folder, through the model class its backbone builds."""
    from transformers import AutoConfig, AutoProcessor

    supported = vlm_backbones()
    hf = AutoConfig.from_pretrained(path, local_files_only=True)
    cls = supported.get(hf.model_type)
    if cls is None:
        raise ConfigError(
            f"{path} holds a {hf.model_type!r} model; plug-vla chat takes the VLM backbones' models: "
            f"{', '.join(sorted(supported))}"
        )
    _, model_class = cls.hf_classes(hf.model_type)
    model = model_class.from_pretrained(
        path, local_files_only=True, dtype=dtype or "auto", attn_implementation="sdpa"
    )
    try:
        processor = AutoProcessor.from_pretrained(path, local_files_only=True)
    except (OSError, ValueError, ImportError, TypeError) as e:
        raise _processor_error(e, path) from e
    return ChatModel(model.to(device).eval(), processor, "hf", cls.family)


def standin_processor(bb: HFVLMBackbone) -> Any:
    """The family's transformers processor for a backbone without processor files (random init):
    its tokenizer and chat template, and an image processor with its normalization and geometry."""
    import transformers as t

    mean, std = (list(v) for v in bb.mean_std)
    h, w = bb.image_size
    mt = bb.vlm.config.model_type
    if mt in ("qwen2_5_vl", "qwen3_vl"):
        geo = {
            "patch_size": bb.patch_size,
            "merge_size": bb.merge_size,
            "temporal_patch_size": bb.temporal_patch_size,
        }
        cell = bb.patch_size * bb.merge_size
        size = {"shortest_edge": cell * cell, "longest_edge": max(h * w, cell * cell) * 4}
        ip = t.Qwen2VLImageProcessor(image_mean=mean, image_std=std, size=size, **geo)
        vp_cls = t.Qwen2VLVideoProcessor if mt == "qwen2_5_vl" else t.Qwen3VLVideoProcessor
        proc_cls = t.Qwen2_5_VLProcessor if mt == "qwen2_5_vl" else t.Qwen3VLProcessor
        vp = vp_cls(image_mean=mean, image_std=std, size=size, **geo)
        return proc_cls(ip, bb.tokenizer, vp, chat_template=bb.chat_template)
    if mt in ("smolvlm", "idefics3"):
        ip = t.SmolVLMImageProcessor(
            do_image_splitting=False,
            size={"longest_edge": h},
            max_image_size={"longest_edge": h},
            image_mean=mean,
            image_std=std,
        )
        return t.SmolVLMProcessor(
            ip,
            bb.tokenizer,
            t.SmolVLMVideoProcessor(),
            image_seq_len=bb.tokens_per_camera,
            chat_template=bb.chat_template,
        )
    if mt == "paligemma":
        ip = t.SiglipImageProcessor(size={"height": h, "width": w}, image_mean=mean, image_std=std)
        ip.image_seq_length = bb.tokens_per_camera
        return t.PaliGemmaProcessor(ip, bb.tokenizer)
    raise ConfigError(f"plug-vla chat: no processor for a {mt!r} backbone without processor files")


def backbone_processor(bb: HFVLMBackbone, where: Path) -> Any:
    """AutoProcessor on the backbone's saved assets when they hold processor files, else the stand-in."""
    from transformers import AutoProcessor

    if any(bb.processor_files.values()):
        with tempfile.TemporaryDirectory(prefix="plug_vla_chat_") as tmp:
            bb.save_assets(Path(tmp))
            try:
                return AutoProcessor.from_pretrained(tmp, local_files_only=True)
            except (OSError, ValueError, ImportError, TypeError) as e:
                raise _processor_error(e, where / "assets" / "backbone") from e
    try:
        return standin_processor(bb)
    except ImportError as e:
        raise _processor_error(e, where / "assets" / "backbone") from e


def lm_notes(bb: HFVLMBackbone, recipe: dict[str, Any]) -> list[str]:
    """What the policy did to the language model that the answers reflect (said before the answer)."""
    notes = []
    cfg = bb.config
    if cfg.layers is not None:
        notes.append(
            f"the policy keeps only the first {cfg.layers} LLM layers (backbone.layers={cfg.layers}): the LM "
            "head reads that layer's output instead of the full model's, so expect degraded text"
        )
    head_params = list(bb.lm_head.parameters())
    frozen = bool(head_params) and not any(p.requires_grad for p in head_params)
    pats = [p for p in cfg.freeze if fnmatch.fnmatchcase("vlm.lm_head.weight", p)]
    if frozen or pats:
        how = f"backbone.freeze {pats}" if pats else "frozen by the backbone's settings"
        notes.append(f"the LM head was frozen in training ({how}): it is the head the backbone started with")
    llm_trained = any(p.requires_grad for p in bb.language_model.parameters())
    vlm_data = ((recipe.get("data") or {}).get("vlm") or {}).get("path")
    if llm_trained and not vlm_data:
        notes.append(
            "the recipe has no VLM co-training (data.vlm): if the policy fine-tuned the LLM, it was on "
            "actions only, and its text may have drifted from the base model's"
        )
    if cfg.lora:
        notes.append("LoRA adapters of the policy are active in the language model")
    if cfg.pretrained is None and cfg.tokenizer is None and not any(bb.processor_files.values()):
        notes.append(
            "the backbone was built from a preset/config (no backbone.pretrained) with the byte-level "
            "stand-in tokenizer: unless its weights were trained on text, the answer is noise"
        )
    return notes


def _precheck_policy_dir(path: Path) -> None:
    """Refuse a policy directory whose backbone is no language model before any weight is read."""
    from plug_vla.compose.load import resolve_policy_path

    src = resolve_policy_path(path)
    if src.kind != "policy":
        return
    try:
        node = json.loads((src.path / "config.json").read_text()).get("backbone") or {}
    except (OSError, json.JSONDecodeError):
        return
    name = node.get("name")
    if not name:
        return
    cls = BACKBONES.get(str(name))
    if not (isinstance(cls, type) and issubclass(cls, HFVLMBackbone)):
        raise ConfigError(_not_lm(src.path, str(name), cls))


def _not_lm(where: Path, name: str, cls: Any) -> str:
    return (
        f"{where}: backbone {name!r} ({getattr(cls, '__name__', cls)}) is not a language model; plug-vla "
        f"chat needs a policy whose backbone is a VLM ({', '.join(sorted(vlm_backbones()))}) or a "
        "Hugging Face VLM folder"
    )


def load_policy_vlm(path: Path, device: torch.device, dtype: torch.dtype | None) -> ChatModel:
    """The VLM inside a policy directory, checkpoint or run directory."""
    from plug_vla.compose.load import load_policy

    _precheck_policy_dir(path)
    policy = load_policy(path)
    bb = policy.backbone
    if not isinstance(bb, HFVLMBackbone):
        name = getattr(getattr(bb, "selected", None), "name", type(bb).__name__)
        raise ConfigError(_not_lm(path, str(name), type(bb)))
    if getattr(bb.vlm, "lm_head", None) is None:
        raise ConfigError(f"{path}: the policy's backbone has no LM head, so it cannot generate text")
    processor = backbone_processor(bb, path)
    model = bb.vlm.to(device)
    if dtype is not None:
        model = model.to(dtype)
    return ChatModel(model.eval(), processor, "policy", bb.family, lm_notes(bb, policy.meta.recipe or {}))


def load_chat_model(path: str | Path, device: str = "auto", dtype: str = "auto") -> ChatModel:
    """A Hugging Face VLM folder or a plug_vla policy (dir / checkpoint / run dir) ready to generate."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such model folder, policy directory, checkpoint or run directory")
    dev = _pick_device(device)
    dt = _pick_dtype(dtype, dev)
    if is_hf_folder(p):
        return load_hf_folder(p, dev, dt)
    return load_policy_vlm(p, dev, dt)


def load_images(files: list[str]) -> list[Any]:
    """The images as RGB PIL images; a clear error naming a missing or unreadable file."""
    from PIL import Image, UnidentifiedImageError

    out = []
    for f in files:
        try:
            with Image.open(f) as im:
                out.append(im.convert("RGB"))
        except FileNotFoundError as e:
            raise FileNotFoundError(f"--image {f}: no such file") from e
        except (UnidentifiedImageError, OSError) as e:
            raise ConfigError(f"--image {f}: not an image PIL can read ({e})") from e
    return out


def chat_inputs(cm: ChatModel, images: list[Any], question: str) -> dict[str, Any]:
    """The processor's inputs for one user turn: the images, then the question (the chat template's
    rendering where the processor has one; PaliGemma's processor prefixes images itself)."""
    proc = cm.processor
    if getattr(proc, "chat_template", None):
        content: list[dict[str, Any]] = [{"type": "image", "image": im} for im in images]
        content.append({"type": "text", "text": question})
        inputs = proc.apply_chat_template(
            [{"role": "user", "content": content}],
            add_generation_prompt=True,
            tokenize=True,
            return_dict=True,
            return_tensors="pt",
        )
    else:
        inputs = proc(text=[question], images=[images] if images else None, return_tensors="pt")
    return dict(inputs)


def generate(
    cm: ChatModel,
    images: list[Any],
    question: str,
    *,
    max_new_tokens: int = 256,
    temperature: float | None = None,
    seed: int | None = None,
) -> tuple[str, list[int]]:
    """(answer text, generated token ids): the model's ``generate``, greedy unless ``temperature`` > 0."""
    if max_new_tokens < 1:
        raise ConfigError(f"--max-new-tokens must be >= 1, got {max_new_tokens}")
    if temperature is not None and temperature <= 0:
        raise ConfigError(f"--temperature must be > 0 (leave it out for greedy decoding), got {temperature}")
    model = cm.model
    dev = next(model.parameters()).device
    dt = next(model.parameters()).dtype
    inputs = {
        k: (v.to(dev, dt) if v.is_floating_point() else v.to(dev)) if isinstance(v, torch.Tensor) else v
        for k, v in chat_inputs(cm, images, question).items()
    }
    kw: dict[str, Any] = {"max_new_tokens": max_new_tokens}
    if temperature is None:
        kw["do_sample"] = False
    else:
        kw.update(do_sample=True, temperature=float(temperature))
        if seed is not None:
            torch.manual_seed(seed)
    tok = getattr(cm.processor, "tokenizer", cm.processor)
    pad = tok.pad_token_id if tok.pad_token_id is not None else tok.eos_token_id
    if pad is not None:
        kw["pad_token_id"] = pad
    with torch.inference_mode():
        out = model.generate(**inputs, **kw)
    new = out[0, inputs["input_ids"].shape[1] :].tolist()
    return cm.processor.decode(new, skip_special_tokens=True), new


_NUM = r"-?\d+(?:\.\d+)?"
_POINT = re.compile(rf'"point_2d"\s*:\s*\[\s*({_NUM})\s*,\s*({_NUM})\s*(?:,\s*({_NUM})\s*)?\]')
_ANSWER = re.compile(r"<answer>(.*?)</answer>", re.S)


def answer_block(text: str) -> str | None:
    """The text inside Embodied-R1.5's ``<answer>...</answer>`` (the last one), if any."""
    found = _ANSWER.findall(text)
    return found[-1].strip() if found else None


def parse_points(text: str, width: int, height: int) -> list[Point]:
    """Every ``"point_2d": [x, y]`` (optionally a third value, depth) in the answer block (or the
    whole text without one), mapped from [0, 1000] to pixels of a ``width`` x ``height`` image."""
    body = answer_block(text)
    out = []
    for m in _POINT.finditer(body if body is not None else text):
        x, y = float(m.group(1)), float(m.group(2))
        depth = float(m.group(3)) if m.group(3) is not None else None
        out.append(Point((x, y), (x / POINT_SCALE * width, y / POINT_SCALE * height), depth))
    return out
