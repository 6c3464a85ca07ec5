"""GalaxeaVLA G0Tiny checkpoint directory -> plug_vla policy directory computing the same actions.

GalaxeaVLA (55d09c8, the last commit with G0Tiny) saves a checkpoint as a directory: ``model.pt``
(``GalaxeaZeroPolicy.state_dict()``, keys ``model.*``; the proprio mixture is the action mixture and
is saved twice), ``ema_model.pt`` when EMA was on, ``dataset_stats.json`` (normalization statistics,
computed after its relative / 6D transforms) and ``config.yaml`` (the training config, written on save
and never read by its loader). The SmolVLM2 tokenizer is not inside: GalaxeaVLA reads it from
``model.tokenizer.tokenizer_params.pretrained_model_name_or_path``, so the importer needs it locally
(``tokenizer=``, or that path when it is a local folder); nothing is looked up in a hub.

The result is our ``smolvlm`` backbone (``prefix: g0tiny``) with the ``flow`` head (``pattern:
g0tiny``) and the ``r1pro_eef_torso`` embodiment with ``convention: g0tiny`` (6D rows, GalaxeaVLA's
q01/q99 normalizer, stepwise action stats, 0/100 action grippers), its statistics taken from
``dataset_stats.json``. Every tensor of the checkpoint finds a place (the proprio copy is checked equal
to the action mixture and dropped), so fine-tuning continues from the same weights; a fine-tune from the
imported directory keeps these statistics (G0Tiny's ``use_pretrained_norm_stats: True``) unless told
otherwise.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from plug_vla.core.config import ConfigError
from plug_vla.importers import load_exact, move_prefix

R1PRO_KEYS = ("left_ee_pose", "left_gripper", "right_ee_pose", "right_gripper", "torso")
R1PRO_RAW = {"left_ee_pose": 7, "left_gripper": 1, "right_ee_pose": 7, "right_gripper": 1, "torso": 4}
R1PRO_CAMS = ("head_rgb", "left_wrist_rgb", "right_wrist_rgb")
STAT_NAMES = ("min", "max", "q01", "q99", "mean", "std")
Weights = Literal["auto", "model", "ema"]


def _need(src: Path, name: str, what: str) -> Path:
    path = src / name
    if not path.is_file():
        raise ConfigError(f"{src} is not a GalaxeaVLA checkpoint directory: no {name} ({what})")
    return path


def read_config(src: Path) -> dict[str, Any]:
    """config.yaml as plain data; checks the model is GalaxeaZero without adaptive norms."""
    from omegaconf import OmegaConf

    path = _need(src, "config.yaml", "the training config GalaxeaVLA writes beside the weights")
    cfg = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    model = cfg.get("model") if isinstance(cfg, dict) else None
    arch = model.get("model_arch") if isinstance(model, dict) else None
    if not isinstance(arch, dict) or "joint" not in arch:
        raise ConfigError(f"{path}: no model.model_arch.joint section (not a GalaxeaZero / G0Tiny config)")
    if "galaxea_zero" not in str(arch.get("model_name", "")):
        raise ConfigError(f"{path}: model_name {arch.get('model_name')!r} is not GalaxeaZero (G0Tiny)")
    if arch.get("action_expert_adaptive_mode"):
        raise ConfigError(
            f"{path}: action_expert_adaptive_mode {arch['action_expert_adaptive_mode']!r} is not supported"
        )
    if "smolvlm" not in str(arch.get("vision", {}).get("name", "")).lower():
        raise ConfigError(
            f"{path}: vision {arch['vision'].get('name')!r}: only G0Tiny's SmolVLM2 tower is supported"
        )
    if int(arch.get("cond_steps", 1)) != 1:
        raise ConfigError(
            f"{path}: cond_steps {arch.get('cond_steps')}: only one observation step is supported"
        )
    return cfg


def find_tokenizer(cfg: dict[str, Any], tokenizer: Path | None) -> Path:
    if tokenizer is not None:
        if not Path(tokenizer).is_dir():
            raise ConfigError(f"--tokenizer {tokenizer}: not a folder")
        return Path(tokenizer)
    params = (cfg["model"].get("tokenizer") or {}).get("tokenizer_params") or {}
    name = str(params.get("pretrained_model_name_or_path", ""))
    if name and Path(name).is_dir():
        return Path(name)
    raise ConfigError(
        f"the checkpoint's tokenizer {name!r} is not a local folder: put SmolVLM2-500M's tokenizer files "
        "(tokenizer.json, tokenizer_config.json) in a folder and pass --tokenizer <folder>"
    )


def pick_weights(src: Path, weights: Weights) -> Path:
    """model.pt or ema_model.pt; ``auto`` takes model.pt (what GalaxeaVLA's own loader reads)."""
    ema = src / "ema_model.pt"
    if weights == "ema":
        return _need(src, "ema_model.pt", "EMA weights; this run saved none, use --weights model")
    path = _need(src, "model.pt", "the weights")
    if weights == "auto" and ema.is_file():
        print(
            f"note: {src} also has ema_model.pt; loading model.pt as GalaxeaVLA does (--weights ema for EMA)"
        )
    return path


def components(
    cfg: dict[str, Any], tok_dir: Path, camera_shapes: dict[str, list[int]] | None = None
) -> tuple[dict, dict, dict]:
    """(backbone, head, embodiment) nodes reproducing the checkpoint's network and data conventions."""
    arch = cfg["model"]["model_arch"]
    joint, vis = arch["joint"], arch["vision"]
    vlm, act = joint["mixture"]["vlm"], joint["mixture"]["action"]
    prox = joint["mixture"].get("proprio", act)
    if (int(prox["hidden_size"]), int(prox["intermediate_size"])) != (
        int(act["hidden_size"]),
        int(act["intermediate_size"]),
    ):
        raise ConfigError("model_arch.joint.mixture: proprio and action differ in size (G0Tiny ties them)")
    vp = arch["vision_projector"]["vision_config"]
    hf = {
        "image_token_id": int(arch["image_token_index"]),
        "scale_factor": int(vp["scale_factor"]),
        "vocab_size": int(arch["vocab_size"]),
        "tie_word_embeddings": True,  # G0Tiny has no LM head: tie ours to the embeddings (no parameters)
        "text_config": {
            "model_type": "llama",
            "vocab_size": int(arch["vocab_size"]),
            "hidden_size": int(vlm["hidden_size"]),
            "intermediate_size": int(vlm["intermediate_size"]),
            "num_hidden_layers": int(joint["num_hidden_layers"]),
            "num_attention_heads": int(joint["num_attention_heads"]),
            "num_key_value_heads": int(joint["num_key_value_heads"]),
            "head_dim": int(joint["head_dim"]),
            "max_position_embeddings": int(joint.get("max_position_embeddings", 8192)),
            "rms_norm_eps": float(joint.get("rms_norm_eps", 1e-5)),
            "rope_theta": float(joint.get("rope_theta", 100000.0)),
            "hidden_act": "silu",
            "attention_bias": bool(joint.get("attention_bias", False)),
            "mlp_bias": False,
            "pad_token_id": int(arch["pad_token_id"]),
            "tie_word_embeddings": True,
        },
        "vision_config": {
            "hidden_size": int(vis["hidden_size"]),
            "intermediate_size": int(vis["intermediate_size"]),
            "num_hidden_layers": int(vis["num_hidden_layers"]),
            "num_attention_heads": int(vis["num_attention_heads"]),
            "num_channels": int(vis.get("num_channels", 3)),
            "image_size": int(vis["image_size"]),
            "patch_size": int(vis["patch_size"]),
            "layer_norm_eps": float(vis.get("layer_norm_eps", 1e-6)),
            "hidden_act": "gelu_pytorch_tanh",
        },
    }
    per_cam = (int(vis["image_size"]) // int(vis["patch_size"])) ** 2 // int(vp["scale_factor"]) ** 2
    if per_cam != int(vis["num_image_tokens"]):
        raise ConfigError(f"vision.num_image_tokens {vis['num_image_tokens']} but the tower makes {per_cam}")
    if int(arch["num_input_images"]) != len(R1PRO_CAMS):
        raise ConfigError(f"num_input_images {arch['num_input_images']}: the R1 Pro schema has 3 cameras")
    backbone = {
        "name": "smolvlm",
        "config": hf,
        "tokenizer": str(tok_dir),
        "prefix": "g0tiny",
        "image_size": int(vis["image_size"]),
        "resize": "resize_uint8",
        "max_text_tokens": int(arch["max_text_tokens"]),
        "attn_implementation": "eager",
    }
    head = {
        "name": "flow",
        "pattern": "g0tiny",
        "attend": "layer_kv",
        "horizon": int(arch["horizon_steps"]),
        "width": int(act["hidden_size"]),
        "depth": int(joint["num_hidden_layers"]),
        "heads": int(joint["num_attention_heads"]),
        "kv_heads": int(joint["num_key_value_heads"]),
        "head_dim": int(joint["head_dim"]),
        "mlp_dim": int(act["intermediate_size"]),
        "rope_base": float(joint.get("rope_theta", 100000.0)),
        "norm_eps": float(joint.get("rms_norm_eps", 1e-5)),
        "num_steps": int(arch.get("num_inference_steps", 10)),
        "decoder_layers": int(arch.get("action_decoder_layers", 2)),
        "time_alpha": 1.5,  # GalaxeaZeroPolicy: Beta(1.5, 1), t_max 0.999
        "time_beta": 1.0,
        "time_min": 0.001,
    }
    check_data_config(cfg)
    embodiment: dict[str, Any] = {
        "name": "r1pro_eef_torso",
        "convention": "g0tiny",
        "horizon": int(arch["horizon_steps"]),
    }
    if camera_shapes:
        bad = sorted(set(camera_shapes) - set(R1PRO_CAMS))
        if bad:
            raise ConfigError(
                f"--camera-shape: unknown camera {bad[0]!r}; the R1 Pro cameras are {R1PRO_CAMS}"
            )
        embodiment["image_shapes"] = {k: list(v) for k, v in camera_shapes.items()}
    return backbone, head, embodiment


def check_data_config(cfg: dict[str, Any]) -> None:
    """When config.yaml has the data section, it must be the R1 Pro eef_torso layout G0Tiny uses."""
    data = cfg.get("data")
    if not isinstance(data, dict):
        return
    meta = (data.get("dataset") or {}).get("shape_meta") or {}
    for group in ("action", "state"):
        keys = [m.get("key") for m in meta.get(group, [])]
        if keys and tuple(keys) != R1PRO_KEYS:
            raise ConfigError(
                f"config.yaml data.dataset.shape_meta.{group}: keys {keys}; the importer maps the R1 Pro "
                f"eef_torso layout {list(R1PRO_KEYS)} (r1pro_eef_torso)"
            )
    proc = data.get("processor") or {}
    mode = proc.get("norm_default_mode", "q01/q99")
    if mode != "q01/q99":
        raise ConfigError(f"config.yaml data.processor.norm_default_mode {mode!r}: G0Tiny's is q01/q99")
    exc = (proc.get("norm_exception_mode") or {}).get("action") or {}
    want = {"left_gripper": "0/100", "right_gripper": "0/100"}
    if exc and dict(exc) != want:
        raise ConfigError(f"config.yaml data.processor.norm_exception_mode.action {exc}: expected {want}")
    if proc.get("use_stepwise_action_norm") is False:
        raise ConfigError("config.yaml data.processor.use_stepwise_action_norm is False: G0Tiny's is True")


def read_stats(src: Path, horizon: int) -> dict[str, dict[str, list]]:
    """dataset_stats.json -> model-space stats of r1pro_eef_torso (stepwise actions, global state)."""
    import json

    path = _need(src, "dataset_stats.json", "its normalization statistics; G0Tiny cannot run without them")
    raw = json.loads(path.read_text())
    out: dict[str, dict[str, list]] = {}
    for group, prefix, which in (
        ("action", "action.", "stepwise_"),
        ("state", "observation.state.", "global_"),
    ):
        block = raw.get(group)
        if not isinstance(block, dict):
            raise ConfigError(f"{path}: no {group!r} section (have {sorted(raw)})")
        for key in R1PRO_KEYS:
            if key not in block:
                raise ConfigError(f"{path}: {group} has no {key!r} (have {sorted(block)})")
            st = {}
            for n in STAT_NAMES:
                if which + n not in block[key]:
                    raise ConfigError(f"{path}: {group}.{key} has no {which + n!r}")
                a = np.asarray(block[key][which + n], dtype=np.float32)
                if group == "state":
                    a = a.reshape(-1)
                elif a.ndim != 2 or a.shape[0] < horizon:
                    raise ConfigError(
                        f"{path}: {group}.{key}.{which + n} has shape {a.shape}; need ({horizon}, dim)"
                    )
                st[n] = a[:horizon].tolist() if group == "action" else a.tolist()
            out[f"{group}:{prefix}{key}:0:{R1PRO_RAW[key]}"] = st
    return out


def map_weights(sd: dict[str, torch.Tensor], layers: int) -> dict[str, torch.Tensor]:
    """GalaxeaZero state dict -> ours; the proprio copy must equal the action mixture; leftovers raise."""
    out: dict[str, torch.Tensor] = {}
    left: list[str] = []
    moves = (
        ("model.embed_tokens.", "backbone.vlm.model.text_model.embed_tokens."),
        ("model.vision_tower.", "backbone.vlm.model.vision_model."),
        ("model.multi_modal_projector.", "backbone.vlm.model.connector."),
        ("model.joint_model.mixtures.vlm.", "backbone.vlm.model.text_model."),
        ("model.joint_model.mixtures.action.", "head.expert."),
        ("model.action_encoder.", "head.expert.action_encoder."),
        ("model.proprio_encoder.", "head.expert.proprio_encoder."),
        ("model.action_decoder.", "head.expert.action_decoder."),
    )
    proprio = "model.joint_model.mixtures.proprio."
    for k, v in sd.items():
        if k.startswith(proprio):
            twin = "model.joint_model.mixtures.action." + k[len(proprio) :]
            if twin not in sd or not torch.equal(sd[twin], v):
                raise ConfigError(
                    f"{k} differs from {twin}: G0Tiny ties the proprio mixture to the action mixture, "
                    "this checkpoint does not (not supported)"
                )
            continue
        if (dst := move_prefix(k, moves)) is None:
            left.append(k)
        else:
            out[dst] = v
    if left:
        raise ConfigError(f"checkpoint tensors with no place in the imported policy: {left[:8]}")
    return out


def convert(
    src: str | Path,
    *,
    tokenizer: str | Path | None = None,
    weights: Weights = "auto",
    camera_shapes: dict[str, list[int]] | None = None,
) -> Any:
    """The ``VLAPolicy`` equivalent to the G0Tiny checkpoint directory ``src`` (not saved)."""
    from plug_vla.compose.build import build_policy

    src = Path(src)
    if not src.is_dir():
        raise ConfigError(f"{src}: not a directory (a GalaxeaVLA checkpoint is a folder with model.pt)")
    cfg = read_config(src)
    wpath = pick_weights(src, weights)
    tok = find_tokenizer(cfg, Path(tokenizer) if tokenizer is not None else None)
    backbone, head, embodiment = components(cfg, tok, camera_shapes)
    stats = read_stats(src, head["horizon"])
    lr = float(cfg["model"].get("learning_rate", 6e-5))
    optim = {
        "lr": lr,
        "betas": list(cfg["model"].get("betas", [0.9, 0.95])),
        "weight_decay": float(cfg["model"].get("weight_decay", 1e-3)),
    }
    recipe = {
        "imported_from": {
            "framework": "galaxea",
            "policy": "g0tiny",
            "path": str(src),
            "weights": wpath.name,
            "tokenizer": str(tok),
            "galaxea_commit": cfg.get("galaxea_commit"),
        }
    }
    policy = build_policy(
        {"backbone": backbone, "head": head, "embodiment": embodiment, "optim": optim, **recipe}, stats=stats
    )
    sd = torch.load(wpath, map_location="cpu", weights_only=True)
    if not isinstance(sd, dict) or not any(str(k).startswith("model.") for k in sd):
        raise ConfigError(f"{wpath}: not a GalaxeaZeroPolicy state dict (no 'model.*' keys)")
    mapped = map_weights(sd, head["depth"])
    return load_exact(policy, mapped, str(wpath), "config.yaml's network")


def import_galaxea(
    src: str | Path,
    out: str | Path,
    *,
    tokenizer: str | Path | None = None,
    weights: Weights = "auto",
    camera_shapes: dict[str, list[int]] | None = None,
    overwrite: bool = False,
) -> Path:
    """Convert ``src`` (a G0Tiny checkpoint directory) into the plug_vla policy directory ``out``."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass --force to replace it)")
    policy = convert(src, tokenizer=tokenizer, weights=weights, camera_shapes=camera_shapes)
    return policy.save_policy_dir(out)
