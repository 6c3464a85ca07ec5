"""Shared setup of the G0Tiny-class benchmarks (``g0tiny_infer.py``, ``g0tiny_train.py``).

The baseline is lerobot 0.6.1's SmolVLA built exactly as ``shared/anchors/lerobot_smolvla/bench.py``
builds it (random init from the local SmolVLM2-500M architecture in ``assets/smolvlm2_500m_cfg``,
16 VLM layers, 720-wide 16-layer expert, three 512 px cameras, 32-step chunks, 10 steps, state and
action dim 14). Its weights are saved with lerobot's own ``save_pretrained`` (with the processor
pipelines holding synthetic normalization statistics) and imported by ``plug-vla import lerobot``,
so both sides compute the same numbers. ``tiny=True`` shrinks the architecture for the CPU.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
FULL_CFG = HERE / "assets" / "smolvlm2_500m_cfg"
CAMS = [
    "observation.images.cam_high",
    "observation.images.cam_left_wrist",
    "observation.images.cam_right_wrist",
]
STATE_DIM = ACTION_DIM = 14
CHUNK, STEPS = 32, 10
INSTRUCTIONS = [
    "pick up the red cube and place it in the bowl",
    "open the drawer",
    "put the green block on the plate then close the box",
    "fold the towel",
]
H100_DENSE_BF16 = 989e12  # datasheet, dense
H100_MEASURED_BF16 = 798e12  # 8192^3 bf16 matmul on these cards (device KINDS.md, 2026-11-13)
H100_MEASURED_BW = 3.0e12  # device-to-device copy, bytes read + written


def tiny_cfg(folder: Path) -> Path:
    """The anchor's architecture folder with tiny text/vision sizes (same tokenizer and processor)."""
    folder.mkdir(parents=True, exist_ok=True)
    for f in FULL_CFG.iterdir():
        shutil.copy(f, folder / f.name)
    cfg = json.loads((FULL_CFG / "config.json").read_text())
    cfg.update(image_token_id=261, scale_factor=2, vocab_size=272)
    cfg["text_config"].update(
        hidden_size=64, intermediate_size=128, num_hidden_layers=4, num_attention_heads=4,
        num_key_value_heads=2, head_dim=16, vocab_size=272,
    )  # fmt: skip
    cfg["vision_config"].update(
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        image_size=32,
        patch_size=4,
    )
    (folder / "config.json").write_text(json.dumps(cfg, indent=2))
    return folder


def setup_lerobot_env() -> None:
    from transformers.models.smolvlm import processing_smolvlm

    if processing_smolvlm.num2words is None:  # only video prompts spell numbers; install it to silence
        processing_smolvlm.num2words = str


def build_lerobot(cfg_dir: Path, img: int) -> tuple[Any, Any]:
    """lerobot's SmolVLAPolicy as the anchor bench builds it (float32, on the CPU)."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    setup_lerobot_env()
    inp = {k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, img, img)) for k in CAMS}
    inp["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
    cfg = SmolVLAConfig(
        vlm_model_name=str(cfg_dir),
        load_vlm_weights=False,
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        num_steps=STEPS,
        input_features=inp,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        resize_imgs_with_padding=(img, img),
        device="cuda" if torch.cuda.is_available() else "cpu",
        push_to_hub=False,
    )
    torch.manual_seed(0)
    policy = SmolVLAPolicy(cfg)
    policy.float()  # transformers builds the VLM in the config's bfloat16; start from one float32 copy
    return cfg, policy


def synthetic_stats(seed: int = 7) -> dict[str, dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": {
            "mean": torch.randn(STATE_DIM, generator=g),
            "std": torch.rand(STATE_DIM, generator=g) + 0.5,
        },
        "action": {
            "mean": torch.randn(ACTION_DIM, generator=g),
            "std": torch.rand(ACTION_DIM, generator=g) + 0.5,
        },
    }


def save_and_import(
    policy: Any, cfg: Any, cfg_dir: Path, work: Path, *, to_dir: bool = False
) -> tuple[Any, Any, Any]:
    """lerobot save_pretrained (+ processors) -> the importer (``plug-vla import lerobot``'s code).
    Returns (pre, post, our VLAPolicy); ``to_dir`` also writes and reloads our policy directory."""
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    from plug_vla.compose.policy import VLAPolicy
    from plug_vla.importers.lerobot_smolvla import convert

    pre, post = make_smolvla_pre_post_processors(cfg, dataset_stats=synthetic_stats())
    src = work / "lerobot_policy"
    policy.save_pretrained(src)
    pre.save_pretrained(src)
    post.save_pretrained(src)
    ours = convert(src, vlm=cfg_dir)
    if to_dir:
        ours = VLAPolicy.from_dir(ours.save_policy_dir(work / "plug_vla_policy"))
    return pre, post, ours


def cast_like_anchor(policy: Any, dtype: torch.dtype) -> None:
    """The anchor's bf16 variant: VLM and expert in bf16, the five small projections in float32."""
    vwe = policy.model.vlm_with_expert
    if dtype == torch.bfloat16:
        vwe.vlm.to(torch.bfloat16)
        vwe.lm_expert.to(torch.bfloat16)
    else:
        policy.float()


def host_inputs(n: int, img: int, seed: int = 0) -> list[dict[str, Any]]:
    """What a robot hands over: HWC uint8 frames per camera, the raw state, the instruction."""
    rng = np.random.default_rng(seed)
    return [
        {
            "images": {k: rng.integers(0, 256, (img, img, 3), dtype=np.uint8) for k in CAMS},
            "state": rng.standard_normal(STATE_DIM).astype(np.float32),
            "task": INSTRUCTIONS[i % len(INSTRUCTIONS)],
        }
        for i in range(n)
    ]


def lerobot_call(
    policy: Any, pre: Any, post: Any, x: dict[str, Any], noise: torch.Tensor | None = None
) -> np.ndarray:
    """The baseline at the same boundary: host frames -> lerobot's env conversion (CHW float in
    [0, 1]) -> its preprocessor (batch, newline, tokenizer, device, normalize) -> predict_action_chunk
    -> postprocessor (unnormalize, CPU) -> numpy."""
    batch: dict[str, Any] = {
        k: torch.from_numpy(v).permute(2, 0, 1).float().div_(255.0)[None] for k, v in x["images"].items()
    }
    batch["observation.state"] = torch.from_numpy(x["state"])[None]
    batch["task"] = [x["task"]]
    with torch.no_grad():
        a = policy.predict_action_chunk(pre(batch), noise=noise)
    return post(a)[0].numpy()


def ours_obs(x: dict[str, Any]) -> dict[str, np.ndarray]:
    return {**x["images"], "observation.state": x["state"]}


def engine_images(engine: Any, x: dict[str, Any]) -> dict[str, np.ndarray]:
    return {c.name: x["images"][c.key] for c in engine.cams}


def rel(a: np.ndarray, ref: np.ndarray) -> float:
    a, ref = np.asarray(a, np.float64), np.asarray(ref, np.float64)
    if not np.isfinite(a).all():
        return float("nan")
    return float(np.linalg.norm(a - ref) / max(np.linalg.norm(ref), 1e-30))


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    k = (len(xs) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def summary(xs: list[float]) -> dict[str, float]:
    return {"n": len(xs), "p50": pct(xs, 0.5), "p90": pct(xs, 0.9), "p99": pct(xs, 0.99),
            "mean": statistics.fmean(xs), "min": min(xs), "max": max(xs)}  # fmt: skip


def sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def time_calls(fn: Callable[[int], Any], warm: int, iters: int) -> tuple[list[float], list[float]]:
    """(host ms, device-event ms) per call; each call synchronized (a call's own latency)."""
    for i in range(warm):
        fn(i)
    sync()
    host, ev = [], []
    cuda = torch.cuda.is_available()
    for i in range(iters):
        if cuda:
            s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            s.record()
        t0 = time.perf_counter()
        fn(i)
        if cuda:
            e.record()
            e.synchronize()
        host.append((time.perf_counter() - t0) * 1e3)
        ev.append(s.elapsed_time(e) if cuda else host[-1])
    return host, ev


def versions() -> dict[str, Any]:
    import transformers

    out: dict[str, Any] = {
        "date": time.strftime("%Y-%m-%d"), "python": sys.version.split()[0], "torch": torch.__version__,
        "transformers": transformers.__version__, "numpy": np.__version__, "host": platform.node(),
    }  # fmt: skip
    try:
        import lerobot

        out["lerobot"] = getattr(lerobot, "__version__", "?")
    except ImportError:
        out["lerobot"] = None
    if torch.cuda.is_available():
        out["gpu"] = torch.cuda.get_device_name(0)
        try:
            out["nvidia_smi"] = subprocess.run(
                ["nvidia-smi", "--query-gpu=name,driver_version,memory.total,clocks.sm,clocks.max.sm,power.limit",
                 "--format=csv,noheader"], capture_output=True, text=True, timeout=20,
            ).stdout.strip()  # fmt: skip
        except Exception as e:  # noqa: BLE001
            out["nvidia_smi"] = repr(e)
    return out


def ceilings() -> dict[str, float]:
    """This card's bf16 matmul rate and copy bandwidth, measured now (METHOD.md: measure, don't assume)."""
    if not torch.cuda.is_available():
        return {}
    n = 8192
    a = torch.randn(n, n, device="cuda", dtype=torch.bfloat16)
    b = torch.randn(n, n, device="cuda", dtype=torch.bfloat16)
    for _ in range(3):
        a @ b
    sync()
    s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    s.record()
    for _ in range(10):
        a @ b
    e.record()
    e.synchronize()
    tflops = 2 * n**3 * 10 / (s.elapsed_time(e) / 1e3)
    x = torch.empty(2**29, device="cuda", dtype=torch.bfloat16)  # 1 GiB
    y = torch.empty_like(x)
    y.copy_(x)
    sync()
    s.record()
    for _ in range(5):
        y.copy_(x)
    e.record()
    e.synchronize()
    bw = 2 * x.numel() * 2 * 5 / (s.elapsed_time(e) / 1e3)
    del a, b, x, y
    torch.cuda.empty_cache()
    return {"bf16_matmul_flops": tflops, "copy_bytes_per_s": bw}


def counts(engine: Any) -> dict[str, Any]:
    """Parameter counts and token counts of the G0Tiny-class model, per part (for FLOP/byte floors)."""
    bb, head = engine.bb, engine.head
    vm = bb.vlm.model.vision_model
    llm = bb.language_model
    n = lambda mod: sum(p.numel() for p in mod.parameters())  # noqa: E731
    vis_layer = n(vm.encoder.layers[0])
    cams = len(engine.cams)
    patches = (engine.size[0] // engine.patch) ** 2
    last = llm.layers[-1].self_attn
    joint = [i for i, k in enumerate(engine.kinds) if k == "joint"]
    cross = [i for i, k in enumerate(engine.kinds) if k == "cross"]
    exp_step = sum(
        n(layer) - (n(layer.prefix_kv) if layer.prefix_kv is not None else 0) for layer in head.layers
    )
    exp_prefix = sum(n(head.layers[i].prefix_kv) for i in cross)
    small = n(head.action_in) + n(head.time_mlp) + n(head.action_out) + n(head.norm)
    return {
        "cams": cams, "patches": patches, "v_width": int(vm.config.hidden_size), "v_layers": len(vm.encoder.layers),
        "vision": vis_layer * len(vm.encoder.layers) + n(vm.embeddings.patch_embedding) + n(vm.post_layernorm),
        "connector": n(bb.vlm.model.connector), "tokens_per_cam": engine.tpc,
        "llm_layer": n(llm.layers[0]), "llm_layers": len(llm.layers), "llm_width": bb.feature_dim,
        "llm_last_kv": last.k_proj.weight.numel() + last.v_proj.weight.numel() + llm.layers[-1].input_layernorm.weight.numel(),
        "heads_dim": engine.heads * engine.hd, "e_heads_dim": engine.e_heads * engine.e_hd,
        "expert_step": exp_step, "expert_prefix_proj": exp_prefix, "small": small, "state_proj": n(head.state_proj),
        "joint": len(joint), "cross": len(cross), "horizon": engine.horizon, "steps": engine.num_steps,
        "text_len": engine.text_len, "n_prefix": engine.n_prefix,
    }  # fmt: skip


def model_flops(c: dict[str, Any], prefix_tokens: int, *, train: str | None = None) -> dict[str, float]:
    """FLOPs per sample (bench/NOTES.md): 2N per token forward; a trained part 6N (forward + backward);
    attention 4 L_q L_k d forward (x3 when trained). ``train``: None (inference: 10 denoising steps),
    "expert" (VLM frozen: one flow-matching forward/backward) or "full"."""
    fv, fl, fe = (6 if train == "full" else 2), (6 if train == "full" else 2), (6 if train else 2)
    av, al, ae = (3 if train == "full" else 1), (3 if train == "full" else 1), (3 if train else 1)
    imgs, t = c["cams"], c["patches"]
    vision = fv * c["vision"] * t * imgs + av * c["v_layers"] * 4 * t * t * c["v_width"] * imgs
    connector = fv * c["connector"] * c["tokens_per_cam"] * imgs
    n_llm = c["llm_layer"] * (c["llm_layers"] - (0 if train else 1)) + (0 if train else c["llm_last_kv"])
    llm = fl * n_llm * prefix_tokens + al * c["llm_layers"] * 4 * prefix_tokens**2 * c["heads_dim"]
    h = c["horizon"]
    steps = 1 if train else c["steps"]
    attn_e = 4 * h * c["e_heads_dim"] * (c["joint"] * (prefix_tokens + h) + c["cross"] * prefix_tokens)
    expert = steps * (fe * (c["expert_step"] + c["small"]) * h + ae * attn_e)
    expert += fe * c["expert_prefix_proj"] * prefix_tokens + fe * c["state_proj"]
    return {"vision": vision, "connector": connector, "llm": llm, "expert": expert,
            "total": vision + connector + llm + expert}  # fmt: skip


def inference_bytes(c: dict[str, Any], bytes_per: int = 2) -> dict[str, float]:
    """Fewest bytes one chunk moves: every weight read once per use (the expert's per-step weights
    ten times: 200 MB do not stay in a 50 MB L2), inputs and outputs negligible."""
    vis = (c["vision"] + c["connector"]) * bytes_per
    llm = (c["llm_layer"] * (c["llm_layers"] - 1) + c["llm_last_kv"]) * bytes_per
    exp = (c["expert_step"] + c["small"]) * bytes_per * c["steps"] + (
        c["expert_prefix_proj"] + c["state_proj"]
    ) * bytes_per
    return {"vision": vis, "llm": llm, "expert": exp, "total": vis + llm + exp}


def time_left() -> float:
    """Seconds before ``$G0_DEADLINE`` (epoch seconds; the device call's limit), inf when unset."""
    d = os.environ.get("G0_DEADLINE")
    return float("inf") if not d else float(d) - time.time()


def min_left(default: float) -> float:
    """Seconds a variant needs before the deadline to be started (``$G0_MIN_LEFT`` overrides)."""
    return float(os.environ.get("G0_MIN_LEFT", default))


def out_dir(arg: str | None) -> Path:
    p = Path(arg or os.environ.get("OUT") or HERE / "out")
    p.mkdir(parents=True, exist_ok=True)
    return p
