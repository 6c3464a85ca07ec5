"""StarVLA QwenOFT run directory (Embodied-R1.5-VLA-LIBERO) -> plug_vla policy directory, same actions.

A StarVLA run directory holds ``config.yaml`` (the config keys the run read), ``dataset_statistics.json``
and ``checkpoints/steps_<N>_pytorch_model.pt`` (``torch.save`` of the state dict; or
``steps_<N>_model.safetensors``; ``final_model/`` holds ``pytorch_model.pt`` / ``model.safetensors``).
StarVLA's own loader takes a checkpoint file and goes two folders up for the config and the
statistics; so does this importer. The network is rebuilt from the base VLM the config names
(``framework.qwenvl.base_vlm``, a local Qwen3-VL folder): only its ``config.json``, tokenizer, chat
template and processor configs are read here, never its weights (the checkpoint holds them all).

What each StarVLA convention becomes (docs/SEEDS.md, "StarVLA"):
- QwenOFT's in-prompt action tokens, CoT template, left padding and final-norm gather -> the
  ``qwen3_vl`` backbone with ``action_tokens: H``, ``instruction_template``, ``padding: left``;
- its MLP-ResNet head -> the ``starvla_oft`` head (tensor for tensor);
- its images (PIL bicubic to ``obs_image_size`` / 224 px, then the processor's smart_resize to 256 px)
  -> ``host_resize`` + ``resize: processor``;
- LIBERO normalization (actions 0-5 min_max, the gripper raw; no state) and the IPEC gripper
  convention (1 open, 0 close) -> ``libero_franka`` with ``action_norm: min_max_starvla``,
  ``binary_gripper``, ``state_key: null``, ``gripper_convention: open_1_close_0``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from plug_vla.core.config import ConfigError
from plug_vla.importers import load_exact

VLM_PREFIX = "qwen_vl_interface.model."
HEAD_PREFIX = "action_model.model."
# StarVLA's MLPResNet names -> the starvla_oft head's
HEAD_KEYS = (
    (r"layer_norm1\.(weight|bias)", r"norm_in.\1"),
    (r"fc1\.(weight|bias)", r"fc_in.\1"),
    (r"mlp_resnet_blocks\.(\d+)\.ffn\.0\.(weight|bias)", r"blocks.\1.norm.\2"),
    (r"mlp_resnet_blocks\.(\d+)\.ffn\.1\.(weight|bias)", r"blocks.\1.fc.\2"),
    (r"layer_norm2\.(weight|bias)", r"norm_out.\1"),
    (r"fc2\.(weight|bias)", r"fc_out.\1"),
)
LIBERO_MIXES = ("libero_all", "libero_goal", "libero_spatial", "libero_object", "libero_10", "libero_90")
# StarVLA's dataloader resizes every LIBERO frame to 224 x 224 with PIL (gr00t_lerobot/datasets.py)
TRAIN_IMAGE_SIZE = [224, 224]


def find_checkpoint(src: Path) -> Path:
    """The checkpoint file of a run directory (the highest step, else final_model/), or ``src`` itself."""
    if src.is_file():
        if src.suffix not in (".pt", ".safetensors"):
            raise ConfigError(f"{src}: a StarVLA checkpoint is a .pt or .safetensors file")
        return src
    if not src.is_dir():
        raise FileNotFoundError(f"{src}: no such StarVLA run directory or checkpoint file")
    found = []
    for f in (src / "checkpoints").glob("steps_*"):
        m = re.match(r"steps_(\d+)_(pytorch_model\.pt|model\.safetensors)$", f.name)
        if m:
            found.append((int(m.group(1)), f.suffix == ".safetensors", f))
    if found:
        return max(found)[2]
    for name in ("pytorch_model.pt", "model.safetensors"):
        if (src / "final_model" / name).is_file():
            return src / "final_model" / name
    raise FileNotFoundError(
        f"{src}: no checkpoints/steps_<N>_pytorch_model.pt, steps_<N>_model.safetensors or "
        "final_model/{pytorch_model.pt,model.safetensors}; pass the checkpoint file itself"
    )


def read_run(ckpt: Path) -> tuple[Path, dict[str, Any], dict[str, Any]]:
    """(run dir, config.yaml, dataset_statistics.json): two folders up from the checkpoint, as StarVLA."""
    run = ckpt.resolve().parents[1]
    cfg_path, stats_path = run / "config.yaml", run / "dataset_statistics.json"
    for path, what in ((cfg_path, "the run's config"), (stats_path, "the normalization statistics")):
        if not path.is_file():
            raise FileNotFoundError(
                f"{path}: missing ({what}); StarVLA keeps it two folders up from the checkpoint "
                f"({ckpt.name}): copy the whole run directory, not the checkpoint alone"
            )
    import yaml

    cfg = yaml.safe_load(cfg_path.read_text()) or {}
    stats = json.loads(stats_path.read_text())
    return run, cfg, stats


def _get(cfg: dict[str, Any], dotted: str, default: Any = None) -> Any:
    node: Any = cfg
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return default
        node = node[part]
    return node


def find_base_vlm(cfg: dict[str, Any], run: Path, override: Path | None) -> Path:
    """The local base-VLM folder (config.json + tokenizer): --base-vlm, else the config's path as
    given (StarVLA runs from its repo root: relative to the working directory), else beside the run."""
    name = _get(cfg, "framework.qwenvl.base_vlm")
    if override is not None:
        if not (override / "config.json").is_file():
            raise ConfigError(f"--base-vlm {override}: no config.json there")
        return override
    if not name:
        raise ConfigError(f"{run / 'config.yaml'}: framework.qwenvl.base_vlm is not set")
    for cand in (Path(name), run / name, run.parent / name):
        if (cand / "config.json").is_file():
            return cand
    raise ConfigError(
        f"{run / 'config.yaml'}: framework.qwenvl.base_vlm {name!r} is not a local folder; the importer "
        "needs only its config.json and tokenizer/processor files (no weights): put them there or "
        "pass --base-vlm <folder>"
    )


def pick_stats(stats: dict[str, Any], key: str | None, where: Path) -> tuple[str, dict[str, Any]]:
    if key is None:
        if len(stats) != 1:
            raise ConfigError(f"{where}: statistics for {sorted(stats)}; pass --unnorm-key (one of them)")
        key = next(iter(stats))
    if key not in stats or "action" not in stats[key]:
        raise ConfigError(f"{where}: no action statistics under {key!r} (have {sorted(stats)})")
    return key, stats[key]


def processor_image_cfg(vlm: Path) -> dict[str, Any]:
    """The image processor's settings from preprocessor_config.json or processor_config.json."""
    for name in ("preprocessor_config.json", "processor_config.json"):
        p = vlm / name
        if p.is_file():
            d = json.loads(p.read_text())
            d = d.get("image_processor", d)
            if "patch_size" in d or "size" in d:
                return d
    return {}


def components(
    cfg: dict[str, Any], vlm: Path, stats: dict[str, Any], where: Path
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any]]:
    """(backbone, head, embodiment nodes, raw stats) computing StarVLA's QwenOFT."""
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize

    fw = _get(cfg, "framework.name")
    if fw != "QwenOFT":
        raise ConfigError(
            f"{where}: framework.name {fw!r}; this importer reads QwenOFT runs (docs/SEEDS.md says which "
            "other StarVLA frameworks map onto plug_vla heads)"
        )
    hf = json.loads((vlm / "config.json").read_text())
    if hf.get("model_type") != "qwen3_vl":
        raise ConfigError(
            f"{vlm / 'config.json'}: model_type {hf.get('model_type')!r}; QwenOFT imports need Qwen3-VL"
        )
    am = _get(cfg, "framework.action_model", {}) or {}
    horizon = am.get("action_horizon")
    if horizon is None and am.get("future_action_window_size") is not None:
        horizon = int(am["future_action_window_size"]) + 1  # StarVLA's apply_config_compat
    horizon = int(horizon or 8)
    action_dim = int(am.get("action_dim", 7))
    mix = str(_get(cfg, "datasets.vla_data.data_mix", ""))
    if action_dim != 7 or not mix.startswith("libero"):
        raise ConfigError(
            f"{where}: data_mix {mix!r}, action_dim {action_dim}: only LIBERO runs (libero_franka, 7 dims) "
            "have an embodiment declaration here"
        )
    if _get(cfg, "datasets.vla_data.include_state") not in (None, False, "False"):
        raise ConfigError(f"{where}: include_state (state as prompt text) is not supported by the importer")
    host = _get(cfg, "datasets.vla_data.obs_image_size") or TRAIN_IMAGE_SIZE
    host = (
        [int(host[1]), int(host[0])] if isinstance(host, list | tuple) else [int(host)] * 2
    )  # (W, H) -> (H, W)
    vc = hf.get("vision_config", {})
    factor = int(vc.get("patch_size", 16)) * int(vc.get("spatial_merge_size", 2))
    pre = processor_image_cfg(vlm)
    size = pre.get("size") or {}
    lo = int(pre.get("min_pixels") or size.get("shortest_edge") or 65536)
    hi = int(pre.get("max_pixels") or size.get("longest_edge") or 16777216)
    image_size = list(smart_resize(host[0], host[1], factor, lo, hi))
    backbone: dict[str, Any] = {
        "name": "qwen3_vl",
        "config": hf,
        "tokenizer": str(vlm.resolve()),
        "attn_implementation": "sdpa",  # StarVLA forces sdpa
        "dtype": "float32",
        "image_size": image_size,
        "resize": "processor",
        "host_resize": host,
        "action_tokens": horizon,
        "padding": "left",
    }
    cot = _get(cfg, "datasets.vla_data.CoT_prompt")
    if cot:
        backbone["instruction_template"] = str(cot)
    head = {"name": "starvla_oft", "horizon": horizon, "width_mult": 2, "blocks": 2}
    embodiment = {
        "name": "libero_franka",
        "state_key": None,  # QwenOFT reads no state
        "action_norm": "min_max_starvla",  # StarVLA's LIBERO data config: x..yaw min_max, gripper raw
        "binary_gripper": True,
        "gripper_convention": "open_1_close_0",  # IPEC-COMMUNITY LIBERO data, read so by StarVLA's client
        "horizon": horizon,
        # StarVLA's LIBERO client hands the server 224 px frames (sim protocol starvla does the same);
        # fine-tuning on the 256 px LeRobot datasets sets image_shapes back to 256 (host_resize: 224)
        "image_shapes": {cam: [3, host[0], host[1]] for cam in ("image", "wrist_image")},
    }
    act = stats["action"]
    raw = {k: [float(v) for v in act[k]] for k in ("mean", "std", "min", "max", "q01", "q99") if k in act}
    lo_a, hi_a = np.asarray(raw["min"][:6]), np.asarray(raw["max"][:6])
    if (hi_a < lo_a).any():
        raise ConfigError(f"{where}: action min > max in dims {np.nonzero(hi_a < lo_a)[0].tolist()}")
    return backbone, head, embodiment, {"action": raw}


def map_weights(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """StarVLA state dict -> ours; a key with no place is an error (listing the first few)."""
    out: dict[str, torch.Tensor] = {}
    left = []
    for k, v in sd.items():
        if k.startswith(VLM_PREFIX):
            out["backbone.vlm." + k[len(VLM_PREFIX) :]] = v
        elif k.startswith(HEAD_PREFIX):
            rest = k[len(HEAD_PREFIX) :]
            for pat, rep in HEAD_KEYS:
                if re.fullmatch(pat, rest):
                    out["head." + re.sub(pat, rep, rest)] = v
                    break
            else:
                left.append(k)
        else:
            left.append(k)
    if left:
        raise ConfigError(f"checkpoint tensors with no place in a QwenOFT policy: {left[:6]}")
    return out


def load_state(ckpt: Path) -> dict[str, torch.Tensor]:
    if ckpt.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(ckpt))
    sd = torch.load(ckpt, map_location="cpu", weights_only=True)
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ConfigError(f"{ckpt}: not a plain state dict (torch.save(model.state_dict()) as StarVLA saves)")
    return sd


def convert(src: str | Path, *, base_vlm: str | Path | None = None, unnorm_key: str | None = None) -> Any:
    """The ``VLAPolicy`` equivalent to the StarVLA run / checkpoint ``src`` (not saved)."""
    from plug_vla.compose.build import build_policy

    ckpt = find_checkpoint(Path(src))
    run, cfg, all_stats = read_run(ckpt)
    vlm = find_base_vlm(cfg, run, Path(base_vlm) if base_vlm is not None else None)
    key, stats = pick_stats(all_stats, unnorm_key, run / "dataset_statistics.json")
    backbone, head, embodiment, raw_stats = components(cfg, vlm, stats, run / "config.yaml")
    lr = _get(cfg, "trainer.learning_rate", {}) or {}
    optim = {
        "lr": float(lr.get("base", 2.5e-5)),
        "backbone_lr": float(lr.get("qwen_vl_interface", lr.get("base", 2.5e-5))),
        "head_lr": float(lr.get("action_model", lr.get("base", 2.5e-5))),
        "weight_decay": float(_get(cfg, "trainer.weight_decay", 0.0) or 0.0),
    }
    recipe = {
        "sim": {"name": "libero", "protocol": "starvla"},  # `plug-vla eval <dir>` runs StarVLA's protocol
        "imported_from": {
            "framework": "starvla",
            "policy": "QwenOFT",
            "checkpoint": str(ckpt),
            "base_vlm": str(vlm),
            "unnorm_key": key,
        },
    }
    policy = build_policy(
        {"backbone": backbone, "head": head, "embodiment": embodiment, "optim": optim, **recipe},
        stats=raw_stats,
    )
    weights = map_weights(load_state(ckpt))
    own = policy.state_dict()
    aliases = {f"backbone.{a}": f"backbone.{b}" for a, b in policy.backbone.tied_aliases().items()}
    for alias, first in aliases.items():  # a tied lm_head is saved twice by torch; ours keeps one name
        if alias in weights and alias not in own:
            if first in weights and not torch.equal(weights[alias], weights[first]):
                raise ConfigError(f"{ckpt}: {alias} differs from {first}, but the base VLM ties them")
            weights.pop(alias)
    return load_exact(policy, weights, str(ckpt), str(vlm / "config.json")).eval()


def import_starvla(
    src: str | Path,
    out: str | Path,
    *,
    base_vlm: str | Path | None = None,
    unnorm_key: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Convert the StarVLA run / checkpoint ``src`` into the plug_vla policy directory ``out``."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass --force to replace it)")
    return convert(src, base_vlm=base_vlm, unnorm_key=unnorm_key).save_policy_dir(out)
