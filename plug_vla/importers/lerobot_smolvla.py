"""lerobot SmolVLA policy directory -> plug_vla policy directory computing the same actions.

lerobot 0.6.1 saves a SmolVLA policy as ``config.json`` (``SmolVLAConfig``), ``model.safetensors``
and its processor pipelines (``policy_preprocessor.json`` / ``policy_postprocessor.json`` with the
normalizer's statistics in ``*_normalizer_processor.safetensors``). The VLM's architecture and
tokenizer are not in that directory: lerobot reads them from ``vlm_model_name`` (a hub id or a
folder), so the importer needs that folder locally (``vlm=``, or ``vlm_model_name`` when it is a
folder); it never looks a name up in a hub or its cache.

The result is our ``smolvlm`` backbone (``prefix: smolvla``: lerobot's prefix layout, the kept text
layers, lerobot's resize-with-pad) with our ``flow`` head (``pattern: smolvla``: the same Llama
expert, layer-wise K/V, state token through the VLM) and a ``custom`` embodiment declaring the
policy's cameras, ``observation.state`` and ``action`` with lerobot's normalization and its padding
to ``max_state_dim`` / ``max_action_dim``. Every tensor of the checkpoint is mapped (none dropped,
none missing), so fine-tuning continues from the same weights.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from plug_vla.core.config import ConfigError
from plug_vla.importers import load_exact, move_prefix

LEROBOT_NORMS = {"MEAN_STD": "mean_std", "MIN_MAX": "min_max", "QUANTILES": "q01_q99", "IDENTITY": "identity"}
STAT_FIELDS = {"mean_std": ("mean", "std"), "min_max": ("min", "max"), "q01_q99": ("q01", "q99")}
VLM_PREFIX = "model.vlm_with_expert.vlm."
EXPERT_PREFIX = "model.vlm_with_expert.lm_expert."
SMALL = {
    "model.state_proj.": "head.state_proj.",
    "model.action_in_proj.": "head.action_in.",
    "model.action_out_proj.": "head.action_out.",
    "model.action_time_mlp_in.": "head.time_mlp.0.",
    "model.action_time_mlp_out.": "head.time_mlp.2.",
}
EXPERT_LAYER = {
    "input_layernorm.weight": "norm1.weight",
    "post_attention_layernorm.weight": "norm2.weight",
    "self_attn.q_proj.weight": "q.weight",
    "self_attn.o_proj.weight": "o.weight",
    "mlp.gate_proj.weight": "mlp.gate.weight",
    "mlp.up_proj.weight": "mlp.up.weight",
    "mlp.down_proj.weight": "mlp.down.weight",
}


def expert_intermediate(width: int, multiplier: int = 4, multiple_of: int = 256) -> int:
    """lerobot smolvlm_with_expert.get_intermediate_size (the expert's SwiGLU width)."""
    h = int(multiplier * int(2 * width / 3))
    return multiple_of * ((h + multiple_of - 1) // multiple_of)


def read_config(src: Path) -> dict[str, Any]:
    path = src / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{src} is not a lerobot policy directory (no config.json)")
    cfg = json.loads(path.read_text())
    if cfg.get("type") != "smolvla":
        raise ConfigError(f"{path}: policy type {cfg.get('type')!r}, this importer reads 'smolvla'")
    for key, bad, why in (
        ("add_image_special_tokens", True, "image special tokens around the camera embeddings"),
        ("adapt_to_pi_aloha", True, "the pi-Aloha joint/gripper conversion"),
        ("use_delta_joint_actions_aloha", True, "delta joint actions"),
    ):
        if cfg.get(key) == bad:
            raise ConfigError(f"{path}: {key}={bad} ({why}) is not supported by the importer")
    if int(cfg.get("empty_cameras", 0)):
        raise ConfigError(f"{path}: empty_cameras > 0 is not supported (declare the cameras instead)")
    if int(cfg.get("n_obs_steps", 1)) != 1:
        raise ConfigError(f"{path}: n_obs_steps must be 1")
    return cfg


def find_vlm(cfg: dict[str, Any], vlm: Path | None) -> Path:
    """The local folder holding the VLM's config.json and tokenizer."""
    if vlm is not None:
        if not (Path(vlm) / "config.json").is_file():
            raise ConfigError(f"--vlm {vlm}: no config.json there")
        return Path(vlm)
    name = str(cfg.get("vlm_model_name", ""))
    if (Path(name) / "config.json").is_file():
        return Path(name)
    # local folders only: nothing here looks a name up in a hub or its cache
    raise ConfigError(
        f"the policy's VLM {name!r} is not a local folder: put its config.json + tokenizer files in "
        "a folder and pass --vlm <folder>"
    )


def read_stats(src: Path) -> tuple[dict[str, dict[str, list[float]]], dict[str, str]]:
    """Normalizer statistics and norm map from lerobot's saved preprocessor pipeline."""
    path = src / "policy_preprocessor.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"{src}: no policy_preprocessor.json (save the processors with the policy: "
            "preprocessor.save_pretrained(dir)); its normalizer holds the dataset statistics"
        )
    steps = json.loads(path.read_text()).get("steps", [])
    for step in steps:
        if step.get("registry_name") == "normalizer_processor":
            norm_map = dict(step.get("config", {}).get("norm_map", {}))
            state_file = step.get("state_file")
            flat = load_file(str(src / state_file)) if state_file else {}
            stats: dict[str, dict[str, list[float]]] = {}
            for k, v in flat.items():
                feat, _, stat = k.rpartition(".")
                stats.setdefault(feat, {})[stat] = v.double().reshape(-1).tolist()
            return stats, norm_map
    raise ConfigError(f"{path}: no normalizer_processor step")


def _norm(norm_map: dict[str, str], kind: str) -> str:
    mode = norm_map.get(kind, "IDENTITY")
    if mode not in LEROBOT_NORMS:
        raise ConfigError(
            f"lerobot normalization {mode!r} for {kind} is not supported ({', '.join(LEROBOT_NORMS)})"
        )
    return LEROBOT_NORMS[mode]


def components(
    cfg: dict[str, Any], vlm_dir: Path, norm_map: dict[str, str]
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """(backbone, head, embodiment) nodes reproducing the lerobot policy."""
    vlm_cfg = json.loads((vlm_dir / "config.json").read_text())
    text = vlm_cfg["text_config"]
    n_vlm = int(cfg.get("num_vlm_layers", -1))
    n_vlm = n_vlm if 0 < n_vlm <= int(text["num_hidden_layers"]) else int(text["num_hidden_layers"])
    n_exp = int(cfg.get("num_expert_layers", -1))
    n_exp = n_exp if n_exp > 0 else n_vlm
    if n_vlm % n_exp:
        raise ConfigError(f"num_vlm_layers {n_vlm} is not a multiple of num_expert_layers {n_exp}")
    if text.get("hidden_act", "silu") != "silu":
        raise ConfigError(f"the expert's activation {text.get('hidden_act')!r} is not supported (silu)")
    size = cfg.get("resize_imgs_with_padding") or [vlm_cfg["vision_config"]["image_size"]] * 2
    if int(size[0]) != int(size[1]):
        raise ConfigError(f"resize_imgs_with_padding {size}: only square targets are supported")
    backbone = {
        "name": "smolvlm",
        "config": vlm_cfg,
        "tokenizer": str(vlm_dir),
        "layers": n_vlm,
        "prefix": "smolvla",
        "image_size": int(size[0]),
        "resize": "pad_left_top",
        "max_instruction_tokens": int(cfg.get("tokenizer_max_length", 48)),
        "attn_implementation": "sdpa",
    }
    if cfg.get("train_expert_only", True):
        backbone["freeze"] = ["vlm.*"]
    elif cfg.get("freeze_vision_encoder", True):
        backbone["freeze"] = ["vlm.model.vision_model.*"]
    width = int(int(text["hidden_size"]) * float(cfg.get("expert_width_multiplier", 0.75)))
    every = int(cfg.get("self_attn_every_n_layers", 2)) if "cross" in str(cfg.get("attention_mode")) else 1
    head = {
        "name": "flow",
        "pattern": "smolvla",
        "attend": "layer_kv",
        "horizon": int(cfg["chunk_size"]),
        "num_steps": int(cfg.get("num_steps", 10)),
        "width": width,
        "depth": n_exp,
        "heads": int(text["num_attention_heads"]),
        "kv_heads": int(text["num_key_value_heads"]),
        "head_dim": int(text.get("head_dim") or int(text["hidden_size"]) // int(text["num_attention_heads"])),
        "mlp_dim": expert_intermediate(width),
        "self_attn_every": max(every, 0),
        "norm_eps": float(text.get("rms_norm_eps", 1e-5)),
        "min_period": float(cfg.get("min_period", 4e-3)),
        "max_period": float(cfg.get("max_period", 4.0)),
        "time_alpha": 1.5,
        "time_beta": 1.0,
        "time_min": 0.001,
    }
    cams, state, action = [], [], []
    for key, feat in cfg.get("input_features", {}).items():
        shape = [int(v) for v in feat["shape"]]
        if feat["type"] == "VISUAL":
            cams.append(
                {
                    "name": key.removeprefix("observation.images.").replace(".", "_"),
                    "key": key,
                    "shape": shape,
                }
            )
        elif feat["type"] == "STATE":
            if key != "observation.state":
                raise ConfigError(f"state feature {key!r}: SmolVLA reads observation.state only")
            state.append({"key": key, "dim": shape[-1], "norm": _norm(norm_map, "STATE")})
    for key, feat in cfg.get("output_features", {}).items():
        if feat["type"] == "ACTION":
            action.append({"key": key, "dim": int(feat["shape"][-1]), "norm": _norm(norm_map, "ACTION")})
    if not cams or len(state) != 1 or len(action) != 1:
        raise ConfigError("the policy must declare cameras, observation.state and one action feature")
    for group, entry, cap in (("state", state[0], "max_state_dim"), ("action", action[0], "max_action_dim")):
        if entry["dim"] > int(cfg.get(cap, 32)):
            raise ConfigError(f"{group} dim {entry['dim']} exceeds {cap} {cfg.get(cap)}")
    embodiment = {
        "name": "custom",
        "spec": {"name": "lerobot_smolvla", "cameras": cams, "state": state, "action": action},
        "pad_state_dim": int(cfg.get("max_state_dim", 32)),
        "pad_action_dim": int(cfg.get("max_action_dim", 32)),
        "instruction_key": "task",
        "horizon": int(cfg["chunk_size"]),
    }
    return backbone, head, embodiment


def map_weights(sd: dict[str, torch.Tensor], joint_layers: set[int]) -> dict[str, torch.Tensor]:
    """lerobot state dict -> ours; every tensor must find a place (raises on leftovers)."""
    out: dict[str, torch.Tensor] = {}
    left = []
    for k, v in sd.items():
        if k.startswith(VLM_PREFIX):
            out["backbone.vlm." + k[len(VLM_PREFIX) :]] = v
        elif k.startswith(EXPERT_PREFIX):
            rest = k[len(EXPERT_PREFIX) :]
            if rest == "norm.weight":
                out["head.norm.weight"] = v
                continue
            parts = rest.split(".", 2)
            if parts[0] != "layers" or len(parts) < 3:
                left.append(k)
                continue
            i, name = int(parts[1]), parts[2]
            if name in EXPERT_LAYER:
                out[f"head.layers.{i}.{EXPERT_LAYER[name]}"] = v
            elif name in ("self_attn.k_proj.weight", "self_attn.v_proj.weight"):
                kv = name.split(".")[1][0]
                out[
                    f"head.layers.{i}.{kv}.weight"
                    if i in joint_layers
                    else f"head.layers.{i}.prefix_kv.{kv}.weight"
                ] = v
            else:
                left.append(k)
        elif (dst := move_prefix(k, SMALL)) is None:
            left.append(k)
        else:
            out[dst] = v
    if left:
        raise ConfigError(f"checkpoint tensors with no place in the imported policy: {left[:8]}")
    return out


def import_smolvla(
    src: str | Path, out: str | Path, *, vlm: str | Path | None = None, overwrite: bool = False
) -> Path:
    """Convert ``src`` (a lerobot SmolVLA policy directory) into the plug_vla policy directory ``out``."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass --force to replace it)")
    return convert(src, vlm=vlm).save_policy_dir(out)


def convert(src: str | Path, *, vlm: str | Path | None = None) -> Any:
    """The ``VLAPolicy`` equivalent to the lerobot SmolVLA policy directory ``src`` (not saved)."""
    from plug_vla.compose.build import build_policy

    src = Path(src)
    cfg = read_config(src)
    vlm_dir = find_vlm(cfg, Path(vlm) if vlm is not None else None)
    stats, norm_map = read_stats(src)
    backbone, head, embodiment = components(cfg, vlm_dir, norm_map)
    optim = {
        "lr": float(cfg.get("optimizer_lr", 1e-4)),
        "betas": list(cfg.get("optimizer_betas", (0.9, 0.95))),
        "eps": float(cfg.get("optimizer_eps", 1e-8)),
        "weight_decay": float(cfg.get("optimizer_weight_decay", 1e-10)),
        "schedule": "cosine",
        "warmup_steps": int(cfg.get("scheduler_warmup_steps", 1000)),
        "total_steps": int(cfg.get("scheduler_decay_steps", 30000)),
        "min_lr_ratio": float(cfg.get("scheduler_decay_lr", 2.5e-6)) / float(cfg.get("optimizer_lr", 1e-4)),
    }
    recipe = {
        "imported_from": {"framework": "lerobot", "policy": "smolvla", "path": str(src), "vlm": str(vlm_dir)}
    }
    policy = build_policy(
        {"backbone": backbone, "head": head, "embodiment": embodiment, "optim": optim, **recipe}, stats=stats
    )
    joint = {i for i, layer in enumerate(policy.head.layers) if layer.kind == "joint"}
    weights = map_weights(load_file(str(src / "model.safetensors")), joint)
    return load_exact(policy, weights, "the SmolVLA checkpoint", "its config.json")
