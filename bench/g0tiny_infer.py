"""G0Tiny-class inference: plug_vla beside lerobot 0.6.1's SmolVLA, same weights, same process.

One action chunk at batch 1: three 512x512 cameras, 32-step chunk, 10 denoising steps, from host
uint8 frames + raw state + the instruction string to host numpy actions, for both sides. Order:

1. build lerobot's SmolVLA as the anchor bench does, save it with lerobot's save_pretrained (plus
   processors with synthetic stats), import it with ``plug-vla import lerobot``;
2. parity before any timing, same inputs and noise: float32 (TF32 off) ours vs lerobot, then bf16
   (lerobot cast as the anchor casts it) against the float32 reference, relative L2 errors;
3. timings, each over ``--iters`` calls after ``--warmup``: the baseline (and its vision / prefix /
   step split as the anchor measures it), then ours, one optimization at a time: the policy's own
   modules (VLAPolicy.predict_action), the engine eager, + CUDA graph, + torch.compile, + both;
   the final variant's split into vision / prefix / denoising from captured sub-graphs;
4. FLOP and byte floors of the configuration and the measured ceilings of this card.

``--tiny`` runs a tiny architecture on the CPU in seconds (no compile, no graphs): what CI runs.
Results: ``$OUT/g0tiny_infer.json`` (or ``--out``) and a summary table at the end.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import g0tiny_common as C  # noqa: E402


def log(*a: Any) -> None:
    print(*a, flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tiny", action="store_true", help="tiny architecture on the CPU (CI)")
    ap.add_argument("--warmup", type=int, default=None)
    ap.add_argument("--iters", type=int, default=None)
    ap.add_argument(
        "--variants",
        default="eager,graph,compile_graph,compile,stage_graph,policy",
        help="policy (VLAPolicy.predict_action), eager (engine), graph (+ one CUDA graph per chunk), compile "
        "(each layer function compiled), compile_graph (both), stage (each stage compiled as one graph: "
        "compile_scope='stage'; eager on the CPU), stage_graph (stage + CUDA graph); compile_at, stage_at "
        "and their _graph forms: the same with inductor's max-autotune-no-cudagraphs mode; stage_math, "
        "stage_eff (+ _graph): stage with the expert's attention on SDPA's math / memory-efficient kernel; "
        "stage_tri (+ _graph): the expert layers through the Triton kernels (plug_vla.accel.kernels); "
        "stage_tria (+ _graph): its attention kernel only; stage_trl (+ _graph): stage_tri with the LLM "
        "prefix's products through the kernels too; stage_tri_nopdl (+ _graph): stage_tri without "
        "programmatic dependent launch",
    )
    ap.add_argument(
        "--profile",
        default="",
        help="graphed variants to profile (e.g. stage_graph): kernels per stage and their device time",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    tiny = args.tiny
    dev = torch.device("cuda" if torch.cuda.is_available() and not tiny else "cpu")
    warm = args.warmup if args.warmup is not None else (1 if tiny else 10)
    iters = args.iters if args.iters is not None else (3 if tiny else 100)
    out = C.out_dir(args.out)
    variants = args.variants.split(",")
    # bf16 on the device; the CPU has no fast bf16 matmul, so the tiny run stays in float32 throughout
    low = torch.bfloat16 if dev.type == "cuda" else torch.float32
    lowname = "bf16" if low == torch.bfloat16 else "fp32"
    if dev.type != "cuda":
        variants = [
            v
            for v in variants
            if v in ("policy", "eager", "stage", "stage_at", "stage_math", "stage_tri", "stage_tria")
        ]
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    res: dict[str, Any] = {"meta": C.versions(), "config": {}, "parity": {}, "runs": []}
    res["meta"].update(device=str(dev), tiny=tiny, warmup=warm, iters=iters, dtype=str(low))
    log("meta", json.dumps(res["meta"]))

    def save() -> None:
        (out / "g0tiny_infer.json").write_text(json.dumps(res, indent=1, default=str))

    from plug_vla.accel import kernels as K
    from plug_vla.accel.smolvla import SmolVLAEngine

    work = Path(tempfile.mkdtemp(prefix="g0tiny_"))
    cfg_dir = C.tiny_cfg(work / "vlm") if tiny else C.FULL_CFG
    img = 32 if tiny else 512
    t0 = time.perf_counter()
    lcfg, lr = C.build_lerobot(cfg_dir, img)
    t_build = time.perf_counter() - t0
    pre, post, ours = C.save_and_import(
        lr, lcfg, cfg_dir, work, to_dir=tiny
    )  # tiny: through the directory too
    t_import = time.perf_counter() - t0 - t_build
    ours = ours.to(dev).eval()
    lr.to(dev).eval()
    res["config"] = {"build_s": t_build, "save_and_import_s": t_import}
    log(f"built lerobot in {t_build:.1f} s, saved + imported in {t_import:.1f} s")
    xs = C.host_inputs(4, img)

    # -- 2. parity ---------------------------------------------------------------------------
    g = torch.Generator(device=dev).manual_seed(123)
    noises = [torch.randn(1, C.CHUNK, 32, device=dev, generator=g) for _ in range(2)]
    par: dict[str, Any] = {}
    ref = [C.lerobot_call(lr, pre, post, xs[i], noise=noises[i].clone()) for i in range(2)]
    e32 = SmolVLAEngine(ours, dtype=torch.float32)
    c = C.counts(e32)
    res["config"]["counts"] = c
    try:  # our policy's own (transformers) modules; the engine below is what is timed
        par["policy_fp32_vs_lerobot_fp32"] = [
            C.rel(ours.predict_action(C.ours_obs(xs[i]), xs[i]["task"], noise=noises[i].clone()), ref[i])
            for i in range(2)
        ]
    except Exception as e:  # noqa: BLE001
        log("!! policy-modules parity failed:", repr(e))
        par["policy_fp32_vs_lerobot_fp32"] = [float("nan")]
    par["engine_fp32_vs_lerobot_fp32"] = [
        C.rel(
            e32.predict(C.engine_images(e32, xs[i]), xs[i]["state"], xs[i]["task"], noise=noises[i]), ref[i]
        )
        for i in range(2)
    ]
    del e32
    C.cast_like_anchor(lr, low)
    lr16 = [C.lerobot_call(lr, pre, post, xs[i], noise=noises[i].clone()) for i in range(2)]
    par["lerobot_bf16_vs_lerobot_fp32"] = [C.rel(lr16[i], ref[i]) for i in range(2)]
    ours.to(low)
    e16 = SmolVLAEngine(ours, dtype=low)
    o16 = [
        e16.predict(C.engine_images(e16, xs[i]), xs[i]["state"], xs[i]["task"], noise=noises[i])
        for i in range(2)
    ]
    par["engine_bf16_vs_lerobot_fp32"] = [C.rel(o16[i], ref[i]) for i in range(2)]
    par["engine_bf16_vs_lerobot_bf16"] = [C.rel(o16[i], lr16[i]) for i in range(2)]
    par["action_rms"] = float((ref[0] ** 2).mean() ** 0.5)
    res["parity"] = par
    log("parity", json.dumps(par))
    save()
    ok32 = max(par["engine_fp32_vs_lerobot_fp32"]) < 1e-4
    ok16 = max(par["engine_bf16_vs_lerobot_fp32"]) < max(3 * max(par["lerobot_bf16_vs_lerobot_fp32"]), 2e-2)
    res["parity"]["pass"] = bool(ok32 and ok16)
    if not res["parity"]["pass"]:
        log("!! parity check failed: timings below compare different functions")

    # -- 3. timings ----------------------------------------------------------------------------
    STAGE[0] = "timing"

    def record(name: str, host: list[float], ev: list[float], **extra: Any) -> dict[str, Any]:
        r = {"name": name, "host_ms": C.summary(host), "event_ms": C.summary(ev), **extra}
        res["runs"].append(r)
        save()
        log(f"[{name}] host p50 {r['host_ms']['p50']:.2f} p99 {r['host_ms']['p99']:.2f} ms | device {r['event_ms']['p50']:.2f} ms"
            + "".join(f" | {k} {v:.2f}" for k, v in extra.items() if isinstance(v, float)))  # fmt: skip
        return r

    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    host, ev = C.time_calls(lambda i: C.lerobot_call(lr, pre, post, xs[i % 4]), warm, iters)
    base = record(
        f"lerobot_{lowname}",
        host,
        ev,
        peak_MiB=torch.cuda.max_memory_allocated() / 2**20 if dev.type == "cuda" else 0.0,
    )
    try:
        base.update(lerobot_split(lr, pre, xs[0], warm, max(2, iters // 2)))
        log("baseline split", {k: base[k] for k in ("vision_ms", "prefix_ms", "step_ms")})
    except Exception as e:  # noqa: BLE001
        log("baseline split failed:", repr(e))
    save()

    def call(engine: Any) -> Any:
        return lambda i: engine.predict(
            C.engine_images(engine, xs[i % 4]), xs[i % 4]["state"], xs[i % 4]["task"]
        )

    n_final = iters if tiny else max(iters, 200)
    engines: dict[str, tuple[Any, float]] = {}  # engine kind -> (engine, build + compile seconds)
    profiles = set(args.profile.split(",")) - {""}

    def engine(kind: str) -> tuple[Any, float]:
        """Built and compiled once per kind (its first call compiles), shared by its variants."""
        if kind not in engines:
            t = time.perf_counter()
            e = SmolVLAEngine(ours, dtype=low, **ENGINE_KINDS[kind](dev.type == "cuda"))
            call(e)(0)
            engines[kind] = (e, time.perf_counter() - t)
            # each kind's own chunk against the float32 reference before it is timed
            chk = [
                C.rel(
                    e.predict(C.engine_images(e, xs[i]), xs[i]["state"], xs[i]["task"], noise=noises[i]),
                    ref[i],
                )
                for i in range(2)
            ]
            res["parity"].setdefault("kinds_vs_lerobot_fp32", {})[kind] = chk
            log(
                f"engine {kind}: built and compiled in {engines[kind][1]:.1f} s; vs lerobot fp32 {max(chk):.2e}"
            )
        return engines[kind]

    def graphed(engine: Any, name: str, **extra: Any) -> None:
        """Capture the chunk, time replays, split it by stage, re-check parity on the final path."""
        t = time.perf_counter()
        engine.capture()
        cap = time.perf_counter() - t
        host, ev = C.time_calls(call(engine), warm, n_final)
        gv, gp = engine.capture(stop="vision"), engine.capture(stop="prefix")
        split = graph_split((gv, gp, engine.graph), max(20, iters // 2))
        chk = [
            C.rel(
                engine.predict(
                    C.engine_images(engine, xs[i]), xs[i]["state"], xs[i]["task"], noise=noises[i]
                ),
                ref[i],
            )
            for i in range(2)
        ]
        try:
            hs = host_split(engine)
        except Exception as e:  # noqa: BLE001 - a diagnostic must not discard the timing
            log(f"!! host_split of {name} failed: {e!r}")
            hs = {"host_split_error": repr(e)}
        r = record(name, host, ev, capture_s=cap, **extra, **split, **hs, final_bf16_vs_lerobot_fp32=max(chk))
        if name.removeprefix("ours_engine_") in profiles:
            try:
                r["profile"] = profile_graphs(
                    {"vision": gv, "vision+prefix": gp, "chunk": engine.graph}, out, name
                )
                log(f"[{name}] kernels per graph", json.dumps(r["profile"]["stages"]))
            except Exception as e:  # noqa: BLE001
                log(f"!! profile of {name} failed: {e!r}")
            save()

    for v in variants:
        if C.time_left() < C.min_left(90):
            log(f"!! skipping {v}: {C.time_left():.0f} s left before the call's deadline")
            res["runs"].append({"name": v, "error": "skipped: deadline"})
            continue
        pdl = K.PDL
        K.PDL = pdl and "nopdl" not in v  # read when the kernels are launched and captured
        try:
            if v == "policy":
                host, ev = C.time_calls(
                    lambda i: ours.predict_action(C.ours_obs(xs[i % 4]), xs[i % 4]["task"]), warm, iters
                )
                record(f"ours_policy_modules_{lowname}", host, ev)
            elif v in ("eager", "graph"):
                if v == "graph":
                    e16.capture()
                host, ev = C.time_calls(call(e16), warm, iters)
                record(f"ours_engine_{v}", host, ev)
            elif v.removesuffix("_graph") in ENGINE_KINDS:
                kind = v.removesuffix("_graph")
                eng, built_s = engine(kind)
                if v.endswith("_graph"):
                    graphed(eng, f"ours_engine_{v}", compile_s=built_s)
                else:  # compiled, no CUDA graph (set aside if one was captured)
                    graph, eng.graph = eng.graph, None
                    host, ev = C.time_calls(call(eng), warm, iters)
                    eng.graph = graph
                    record(f"ours_engine_{v}", host, ev, compile_s=built_s)
            else:
                raise ValueError(f"unknown variant {v!r}")
        except Exception as e:  # noqa: BLE001
            log(f"!! variant {v} failed: {e!r}")
            res["runs"].append({"name": v, "error": repr(e), "tb": traceback.format_exc()[-3000:]})
            save()
        finally:
            K.PDL = pdl

    # what the Triton kernels' first-use timing chose, per shape (microseconds per launch in a graph)
    res["kernel_timings"] = {str(k): v for k, v in K.TIMINGS.items()}
    # -- 4. floors -----------------------------------------------------------------------------
    prefix_tokens = (
        len(C.CAMS) * c["tokens_per_cam"]
        + len(e16.tokens(xs[0]["task"])[0][: e16.tokens(xs[0]["task"])[1]])
        + 1
    )
    fl = C.model_flops(c, prefix_tokens)
    by = C.inference_bytes(c)
    ceil = C.ceilings()
    peak = ceil.get("bf16_matmul_flops", C.H100_MEASURED_BF16)
    bw = ceil.get("copy_bytes_per_s", C.H100_MEASURED_BW)
    floor = {k: max(fl.get(k, 0.0) / peak, by.get(k, 0.0) / bw) * 1e3 for k in ("vision", "llm", "expert")}
    floor["vision"] += fl["connector"] / peak * 1e3
    res["floors"] = {"prefix_tokens": prefix_tokens, "flops": fl, "bytes": by, "ceilings": ceil,
                     "flop_ms": fl["total"] / peak * 1e3, "byte_ms": by["total"] / bw * 1e3,
                     "floor_ms_per_stage": floor, "floor_ms": sum(floor.values())}  # fmt: skip
    save()

    # -- summary -------------------------------------------------------------------------------
    log(
        f"\nSUMMARY {res['meta'].get('gpu', dev)} torch {res['meta']['torch']} transformers {res['meta']['transformers']}"
    )
    b50 = base["host_ms"]["p50"]
    for r in res["runs"]:
        if "host_ms" in r:
            h = r["host_ms"]
            log(f"{r['name']:28s} p50 {h['p50']:8.2f} ms  p99 {h['p99']:8.2f} ms  x{b50 / h['p50']:6.1f} vs baseline"
                + (f"  vision {r['vision_ms']:.2f} prefix {r['prefix_ms']:.2f} denoise {r['denoise_ms']:.2f}" if "denoise_ms" in r else ""))  # fmt: skip
        else:
            log(f"{r['name']:28s} ERROR {r.get('error')}")
    f = res["floors"]
    log(f"floors: {f['flops']['total'] / 1e9:.0f} GFLOP -> {f['flop_ms']:.2f} ms; {f['bytes']['total'] / 1e9:.2f} GB -> "
        f"{f['byte_ms']:.2f} ms; per-stage floor {f['floor_ms']:.2f} ms")  # fmt: skip
    log("parity", json.dumps(res["parity"]))
    return 0 if res["parity"]["pass"] else 1


def host_split(engine: Any, n: int = 50) -> dict[str, float]:
    """Where a graphed call's host time goes (medians, ms), step by step as ``predict`` runs: the
    frames into pinned memory and up, the vision graph's launch, the instruction (cycling through
    four, so re-staged), state and noise staged while vision runs, the rest's launch, then the
    actions' copy back and the wait for the GPU."""
    xs = C.host_inputs(4, engine.size[0])
    names = ("frames", "launch_vision", "stage_rest", "launch_rest", "wait")
    parts: dict[str, list[float]] = {k: [] for k in names}
    for i in range(n):
        x = xs[i % 4]
        imgs = C.engine_images(engine, x)
        C.sync()
        t = [time.perf_counter()]
        engine.stage_frames(imgs)
        t.append(time.perf_counter())
        engine.graph.vision.replay()
        t.append(time.perf_counter())
        engine.stage_rest(x["state"], x["task"])
        t.append(time.perf_counter())
        engine.graph.rest.replay()
        t.append(time.perf_counter())
        engine._bufs["h_out"].copy_(engine._bufs["out"], non_blocking=True)
        C.sync()
        t.append(time.perf_counter())
        for k, a, b in zip(names, t[:-1], t[1:], strict=True):
            parts[k].append((b - a) * 1e3)
    return {f"host_{k}_ms": C.pct(v, 0.5) for k, v in parts.items()}


def graph_split(graphs: tuple[Any, Any, Any], n: int) -> dict[str, float]:
    """Device time of the captured full graph and of graphs stopping after vision / after the prefix."""

    def t(graph: Any) -> float:
        _, ev = C.time_calls(lambda i: graph.replay(), 3, n)
        return C.pct(ev, 0.5)

    tv, tp, ta = (t(g) for g in graphs)
    return {"vision_ms": tv, "prefix_ms": tp - tv, "denoise_ms": ta - tp, "graph_replay_ms": ta}


MAX_AUTOTUNE = "max-autotune-no-cudagraphs"  # the chunk's own CUDA graph stands in for inductor's
# engine kinds a variant names (``<kind>`` compiled, ``<kind>_graph`` compiled + one CUDA graph);
# each maps "on a GPU?" to SmolVLAEngine's keyword arguments (no inductor on the CI CPU)
ENGINE_KINDS: dict[str, Callable[[bool], dict[str, Any]]] = {
    "compile": lambda gpu: {"compile": True},
    "stage": lambda gpu: {"compile": gpu, "compile_scope": "stage"},
    "compile_at": lambda gpu: {"compile": True, "compile_mode": MAX_AUTOTUNE},
    "stage_at": lambda gpu: {"compile": gpu, "compile_scope": "stage", "compile_mode": MAX_AUTOTUNE},
    # the denoising loop's attention off cuDNN (9.4 us + a memset per call at 32 query rows)
    "stage_math": lambda gpu: {"compile": gpu, "compile_scope": "stage", "expert_attention": ("math",)},
    "stage_eff": lambda gpu: {"compile": gpu, "compile_scope": "stage", "expert_attention": ("efficient",)},
    # the expert layers through plug_vla.accel.kernels (Triton: one attention kernel per layer,
    # skinny GEMMs with SwiGLU fused); on the CPU their PyTorch reference (TRITON_INTERPRET=1: the
    # Triton code itself, interpreted)
    "stage_tri": lambda gpu: {"compile": gpu, "compile_scope": "stage", "expert_kernels": "triton"},
    "stage_tria": lambda gpu: {"compile": gpu, "compile_scope": "stage", "expert_kernels": "triton-attn"},
    # stage_tri with the LLM prefix's products through the same kernels
    "stage_trl": lambda gpu: {
        "compile": gpu,
        "compile_scope": "stage",
        "expert_kernels": "triton",
        "llm_kernels": True,
    },  # fmt: skip
}
# stage_tri without programmatic dependent launch (the bench turns plug_vla.accel.kernels.PDL off
# while a variant named *nopdl* runs)
ENGINE_KINDS["stage_tri_nopdl"] = ENGINE_KINDS["stage_tri"]


def profile_graphs(graphs: dict[str, Any], out: Path, name: str, reps: int = 5) -> dict[str, Any]:
    """Kernels each captured graph launches and their device time (torch.profiler over ``reps``
    replays): the number of kernels and their mean length say whether a stage is bound by launch
    latency or by the work in its kernels. Writes ``profile_<name>.txt`` (kernels by device time)."""
    from torch.profiler import ProfilerActivity, profile

    cuda = torch.cuda.is_available()
    acts = [ProfilerActivity.CUDA] if cuda else [ProfilerActivity.CPU]
    stages: dict[str, Any] = {}
    tables = []
    for stage, graph in graphs.items():
        graph.replay()
        C.sync()
        with profile(activities=acts) as prof:
            for _ in range(reps):
                graph.replay()
            C.sync()
        kind = torch.autograd.DeviceType.CUDA if cuda else torch.autograd.DeviceType.CPU
        evs = [e for e in prof.events() if e.device_type == kind]
        times = [float(getattr(e, "device_time", 0.0) if cuda else e.cpu_time) for e in evs]
        stages[stage] = {
            "kernels": round(len(evs) / reps, 1),
            "busy_ms": round(sum(times) / reps / 1e3, 3),
            "mean_kernel_us": round(sum(times) / max(len(evs), 1), 2),
        }
        sort = "self_cuda_time_total" if cuda else "self_cpu_time_total"
        tables.append(
            f"== {stage} ({reps} replays)\n" + prof.key_averages().table(sort_by=sort, row_limit=25)
        )
    if "vision+prefix" in stages and "chunk" in stages:
        stages["denoise"] = {
            k: round(stages["chunk"][k] - stages["vision+prefix"][k], 3) for k in ("kernels", "busy_ms")
        }
        n = stages["denoise"]["kernels"]
        stages["denoise"]["mean_kernel_us"] = round(stages["denoise"]["busy_ms"] * 1e3 / max(n, 1), 2)
    path = out / f"profile_{name}.txt"
    path.write_text(json.dumps(stages, indent=1) + "\n\n" + "\n\n".join(tables))
    return {"stages": stages, "table": str(path)}


def lerobot_split(policy: Any, pre: Any, x: dict[str, Any], warm: int, n: int) -> dict[str, float]:
    """The anchor bench's split of lerobot's chunk: vision, prefix (incl. vision), one denoise step."""
    from lerobot.policies.common.vla_utils import make_att_2d_masks

    batch: dict[str, Any] = {
        k: torch.from_numpy(v).permute(2, 0, 1).float().div_(255.0)[None] for k, v in x["images"].items()
    }
    batch["observation.state"] = torch.from_numpy(x["state"])[None]
    batch["task"] = [x["task"]]
    b = pre(batch)
    m = policy.model
    with torch.no_grad():
        images, img_masks = policy.prepare_images(b)
        state = policy.prepare_state(b)
        lt, lm = b["observation.language.tokens"], b["observation.language.attention_mask"]

        def vision(_: int) -> None:
            for im in images:
                m.vlm_with_expert.embed_image(im)

        def prefix(_: int) -> Any:
            pe, ppm, pam = m.embed_prefix(images, img_masks, lt, lm, state=state)
            _, kv = m.vlm_with_expert.forward(attention_mask=make_att_2d_masks(ppm, pam), position_ids=torch.cumsum(ppm, 1) - 1,
                                              past_key_values=None, inputs_embeds=[pe, None], use_cache=True)  # fmt: skip
            return ppm, kv

        ppm, kv = prefix(0)
        xt = torch.randn(1, policy.config.chunk_size, policy.config.max_action_dim, device=state.device)
        tt = torch.full((1,), 0.5, device=state.device)

        def step(_: int) -> None:
            m.denoise_step(prefix_pad_masks=ppm, past_key_values=kv, x_t=xt, timestep=tt)

        out = {}
        for name, fn in (("vision_ms", vision), ("prefix_ms", prefix), ("step_ms", step)):
            _, ev = C.time_calls(fn, warm, n)
            out[name] = C.pct(ev, 0.5)
    return out


STAGE = ["setup"]

if __name__ == "__main__":
    try:
        sys.exit(main())
    except Exception:
        traceback.print_exc()
        sys.exit(3 if STAGE[0] == "setup" else 1)  # 3: failed before any timing (environment)
