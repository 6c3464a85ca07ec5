"""G0Tiny-class training throughput: plug_vla beside lerobot 0.6.1's SmolVLA, same weights, same process.

Both train the flow-matching loss at batch 8 and 32 in bf16 (the anchor's variant: bf16 weights,
AdamW with lerobot's preset, grad-norm clip 10), random init imported from the baseline's model:

- ``expert``: the baseline's trainable set (VLM frozen, vision frozen; expert + state/action
  projections trained);
- ``full``: everything trained (lerobot's full fine-tune freezes only what its forward never uses).

Per row: median step time over ``--iters`` steps after ``--warmup`` (each step synchronized, as the
anchor's ``float(loss)`` does), samples/s, peak memory, MFU (bench/NOTES.md: 6N per token for trained
parameters, 2N for frozen ones, plus attention) against 989 TFLOP/s (datasheet), 798 (measured on
these cards) and this card now. Ours is fed from pinned host uint8 batches (decoded ahead: frames,
state, actions, tokenized instructions), copied on a side stream while the previous step computes;
the same steps from one device-resident batch give the data-wait fraction. The loader's own rate is
a pre-decoded uint8 cache gathered into pinned batches on the CPU (VLADataModule's ``cache_decoded``).

``--tiny`` runs a tiny architecture on the CPU in seconds (what CI runs).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import g0tiny_common as C  # noqa: E402


def log(*a: Any) -> None:
    print(*a, flush=True)


def lerobot_batch(
    b: int, img: int, dev: torch.device, gen: torch.Generator, lang: int = 16
) -> dict[str, Any]:
    """The anchor bench's training batch (device floats, random tokens)."""
    out: dict[str, Any] = {k: torch.rand(b, 3, img, img, generator=gen).to(dev) for k in C.CAMS}
    out["observation.state"] = torch.randn(b, C.STATE_DIM, generator=gen).to(dev)
    out["observation.language.tokens"] = torch.randint(9, 100, (b, lang), generator=gen).to(dev)
    out["observation.language.attention_mask"] = torch.ones(b, lang, dtype=torch.bool, device=dev)
    out["action"] = torch.randn(b, C.CHUNK, C.ACTION_DIM, generator=gen).to(dev)
    out["action_is_pad"] = torch.zeros(b, C.CHUNK, dtype=torch.bool, device=dev)
    return out


def host_batch(engine: Any, b: int, img: int, rng: np.random.Generator, pin: bool) -> dict[str, torch.Tensor]:
    """One decoded batch in host memory: uint8 frames, raw state/actions, padded instruction ids."""
    rows = [engine.tokens(C.INSTRUCTIONS[int(i)]) for i in rng.integers(0, len(C.INSTRUCTIONS), b)]
    t = {
        "images": torch.from_numpy(rng.integers(0, 256, (b, len(C.CAMS), 3, img, img), dtype=np.uint8)),
        "state": torch.from_numpy(rng.standard_normal((b, C.STATE_DIM)).astype(np.float32)),
        "actions": torch.from_numpy(rng.standard_normal((b, C.CHUNK, C.ACTION_DIM)).astype(np.float32)),
        "is_pad": torch.zeros(b, C.CHUNK, dtype=torch.bool),
        "ids": torch.tensor([r[0] for r in rows]),
        "tmask": torch.arange(engine.text_len)[None] < torch.tensor([r[1] for r in rows])[:, None],
        "cmask": torch.ones(b, len(C.CAMS), dtype=torch.bool),
    }
    return {k: v.pin_memory() if pin else v for k, v in t.items()}


def loader_rate(b: int, img: int, frames: int = 64, reps: int = 10) -> dict[str, float]:
    """CPU gather of uint8 frames from a pre-decoded cache into a (pinned) batch: samples/s."""
    cache = torch.randint(0, 256, (frames, len(C.CAMS), 3, img, img), dtype=torch.uint8)
    out = torch.empty((b, *cache.shape[1:]), dtype=torch.uint8, pin_memory=torch.cuda.is_available())
    rng = np.random.default_rng(0)
    ts = []
    for _ in range(reps):
        idx = torch.from_numpy(rng.integers(0, frames, b))
        t0 = time.perf_counter()
        torch.index_select(cache, 0, idx, out=out)
        ts.append(time.perf_counter() - t0)
    s = C.pct(ts, 0.5)
    return {"batch": b, "ms_per_batch": s * 1e3, "samples_per_s": b / s, "threads": torch.get_num_threads()}


def set_trainable_ours(policy: Any, mode: str) -> int:
    for n, p in policy.named_parameters():
        if mode == "full":
            p.requires_grad_(
                not n.startswith("backbone.vlm.lm_head") and n != "backbone.vlm.model.text_model.norm.weight"
            )
        else:
            p.requires_grad_(n.startswith("head."))
    return sum(p.numel() for p in policy.parameters() if p.requires_grad)


def set_trainable_lerobot(policy: Any, mode: str) -> int:
    vwe = policy.model.vlm_with_expert
    if mode == "full":
        vwe.train_expert_only = False
        vwe.freeze_vision_encoder = False
        for p in vwe.vlm.parameters():
            p.requires_grad_(True)
        vwe.set_requires_grad()  # re-freezes what lerobot's full fine-tune never uses
    return sum(p.numel() for p in policy.parameters() if p.requires_grad)


def adamw(
    params: list[torch.Tensor], cfg: Any, fused: bool, capturable: bool = False
) -> torch.optim.Optimizer:
    kw = {"lr": cfg.optimizer_lr, "betas": cfg.optimizer_betas, "eps": cfg.optimizer_eps,
          "weight_decay": cfg.optimizer_weight_decay}  # fmt: skip
    if fused:
        kw["fused"] = True
    if capturable:
        kw["capturable"] = True
    return torch.optim.AdamW(params, **kw)


def parse_ours(spec: str) -> list[tuple[str, list[str], str]]:
    """``--ours`` items ``graph|eager:part+part[@scope]`` separated by ';' -> (kind, parts, scope)."""
    out = []
    for item in filter(None, (x.strip() for x in spec.split(";"))):
        kind, _, rest = item.partition(":")
        parts, _, scope = rest.partition("@")
        if kind not in ("eager", "graph") or (scope or "layer") not in ("layer", "stage"):
            raise SystemExit(f"--ours: bad item {item!r} (want eager|graph:part+part[@layer|stage])")
        out.append((kind, [x for x in parts.split("+") if x], scope or "layer"))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tiny", action="store_true", help="tiny architecture on the CPU (CI)")
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes (default 8,32; tiny 2)")
    ap.add_argument("--modes", default="expert,full")
    ap.add_argument("--warmup", type=int, default=None)
    ap.add_argument("--iters", type=int, default=None)
    ap.add_argument("--compile", default="vision,llm", help="engine parts to torch.compile ('' for none)")
    ap.add_argument(
        "--ours",
        default=None,
        help="our variants, ';'-separated 'eager|graph:part+part[@layer|stage]' (graph: the whole step as "
        "one CUDA graph, plug_vla.accel.graphed; parts compiled); default 'eager:<--compile>'",
    )
    ap.add_argument("--ours-batches", default=None, help="our batch sizes (default: --batches)")
    ap.add_argument(
        "--full-batches", default=None, help="batch sizes of the full fine-tune (default: --batches)"
    )
    ap.add_argument("--no-baseline-full", action="store_true", help="skip lerobot's full fine-tune rows")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    tiny = args.tiny
    dev = torch.device("cuda" if torch.cuda.is_available() and not tiny else "cpu")
    cuda = dev.type == "cuda"
    dt = torch.bfloat16 if cuda else torch.float32
    batches = [int(b) for b in (args.batches or ("2" if tiny else "8,32")).split(",")]
    modes = args.modes.split(",")
    warm = args.warmup if args.warmup is not None else (1 if tiny else 5)
    iters = args.iters if args.iters is not None else (2 if tiny else 20)
    parts = [p for p in args.compile.split(",") if p] if cuda else []
    ours_spec = parse_ours(args.ours or f"eager:{'+'.join(parts)}")
    if not cuda:  # the CPU check runs every variant's code path eagerly, nothing compiled
        ours_spec = [(k, [], sc) for k, _, sc in ours_spec]
    ours_batches = [int(b) for b in args.ours_batches.split(",")] if args.ours_batches else batches
    full_batches = [int(b) for b in args.full_batches.split(",")] if args.full_batches else batches
    out = C.out_dir(args.out)
    res: dict[str, Any] = {"meta": C.versions(), "runs": []}
    res["meta"].update(device=str(dev), tiny=tiny, dtype=str(dt), warmup=warm, iters=iters, compile=parts)
    log("meta", json.dumps(res["meta"]))

    def save() -> None:
        (out / "g0tiny_train.json").write_text(json.dumps(res, indent=1, default=str))

    from plug_vla.accel.smolvla import SmolVLAEngine

    work = Path(tempfile.mkdtemp(prefix="g0tiny_train_"))
    cfg_dir = C.tiny_cfg(work / "vlm") if tiny else C.FULL_CFG
    img = 32 if tiny else 512
    lcfg, lr = C.build_lerobot(cfg_dir, img)
    _, _, ours = C.save_and_import(lr, lcfg, cfg_dir, work)
    lr.to(dev)
    C.cast_like_anchor(lr, dt)
    ours.to(dev, dt)
    engine = SmolVLAEngine(ours, dtype=dt)
    c = C.counts(engine)
    ceil = C.ceilings()
    peaks = {"989": C.H100_DENSE_BF16, "798": C.H100_MEASURED_BF16}
    if ceil:
        peaks["now"] = ceil["bf16_matmul_flops"]
    res["ceilings"] = ceil
    # FLOPs per sample: the baseline's prefix (16 random tokens + 192 image tokens + state) and ours
    # (the instructions' own tokens) are within a few tokens; one count for both keeps MFU comparable
    prefix_tokens = len(C.CAMS) * c["tokens_per_cam"] + 16 + 1
    flops = {m: C.model_flops(c, prefix_tokens, train=m) for m in ("expert", "full")}
    res["flops_per_sample"] = flops
    res["counts"] = c

    def row(name: str, mode: str, b: int, ms: list[float], peak: float, trainable: int, **extra: Any) -> None:
        p50 = C.pct(ms, 0.5)
        sps = b / (p50 / 1e3)
        f = flops[mode]["total"] * sps
        r = {"name": name, "mode": mode, "batch": b, "step_ms": C.summary(ms), "samples_per_s": sps,
             "peak_MiB": peak, "trainable": trainable, "tflops": f / 1e12,
             **{f"mfu_{k}": f / v for k, v in peaks.items()}, **extra}  # fmt: skip
        res["runs"].append(r)
        save()
        log(f"[{name}] {mode} B={b}: step {p50:.1f} ms -> {sps:.1f} samples/s, {f / 1e12:.0f} TFLOP/s "
            f"(MFU {r['mfu_798']:.1%} of 798), peak {peak:.0f} MiB, trainable {trainable / 1e6:.1f}M"
            + "".join(f", {k} {v:.3f}" for k, v in extra.items() if isinstance(v, float)))  # fmt: skip

    def peak_reset() -> None:
        if cuda:
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()

    def peak() -> float:
        return torch.cuda.max_memory_allocated() / 2**20 if cuda else 0.0

    # -- loss parity at the first step (same batch, noise, time) ---------------------------------
    try:
        g = torch.Generator().manual_seed(3)
        hb = host_batch(engine, 2, img, np.random.default_rng(1), False)
        noise = torch.randn(2, C.CHUNK, 32, generator=g).to(dev)
        tm = (torch.rand(2, generator=g) * 0.9 + 0.05).to(dev)
        lb: dict[str, Any] = {k: hb["images"][:, i].float().div(255).to(dev) for i, k in enumerate(C.CAMS)}
        lb["observation.state"] = C_norm(lr, "observation.state", hb["state"].to(dev))
        lb["action"] = C_norm(lr, "action", hb["actions"].to(dev))
        lb["observation.language.tokens"] = hb["ids"].to(dev)
        lb["observation.language.attention_mask"] = hb["tmask"].to(dev)
        lb["action_is_pad"] = hb["is_pad"].to(dev)
        with torch.no_grad():
            ref, _ = lr.forward(lb, noise=noise.clone(), time=tm.clone())
            d = {k: v.to(dev) for k, v in hb.items()}
            got = SmolVLAEngine(ours, dtype=dt).loss(d["images"], d["cmask"], d["ids"], d["tmask"], d["state"], d["actions"], d["is_pad"],
                              noise=noise.clone(), time=tm.clone())  # fmt: skip
        res["loss_parity"] = {
            "lerobot": float(ref),
            "ours": float(got),
            "rel": abs(float(got) - float(ref)) / abs(float(ref)),
        }
        log("loss parity", res["loss_parity"])
    except Exception as e:  # noqa: BLE001
        log("!! loss parity failed:", repr(e))
        res["loss_parity"] = {"error": repr(e)}
    save()

    # -- baseline --------------------------------------------------------------------------------
    STAGE[0] = "timing"
    gen = torch.Generator().manual_seed(99)
    for mode in modes:
        if mode == "full" and args.no_baseline_full:
            continue
        trainable = set_trainable_lerobot(lr, mode)
        for b in batches:
            try:
                peak_reset()
                ms = steps_lerobot(lr, lcfg, b, img, dev, gen, warm, iters)
                row("lerobot", mode, b, ms, peak(), trainable)
            except Exception as e:  # noqa: BLE001
                log(f"!! lerobot {mode} B={b} failed: {e!r}")
                res["runs"].append({"name": "lerobot", "mode": mode, "batch": b, "error": repr(e)})
                save()
            lr.zero_grad(set_to_none=True)
    lr.to("cpu")
    if cuda:
        torch.cuda.empty_cache()

    # -- ours ------------------------------------------------------------------------------------
    rng = np.random.default_rng(5)
    for kind, vparts, scope in ours_spec:
        name = (
            f"ours_{kind}"
            + (f"[{'+'.join(vparts)}]" if vparts else "")
            + ("@stage" if scope == "stage" else "")
        )
        try:
            torch._dynamo.reset()
            eng = SmolVLAEngine(ours, dtype=dt, compile=vparts, compile_scope=scope)
        except Exception as e:  # noqa: BLE001
            log(f"!! {name}: engine failed: {e!r}")
            res["runs"].append({"name": name, "mode": "-", "batch": 0, "error": repr(e)})
            continue
        for mode in modes:
            trainable = set_trainable_ours(ours, mode)
            ours.train()
            sizes = full_batches if mode == "full" else ours_batches
            if kind == "graph" and sizes and C.time_left() >= C.min_left(60):
                try:
                    chk = graph_vs_eager(eng, ours, lcfg, mode, sizes[0], img, dev)
                    res.setdefault("graph_vs_eager", {})[f"{name} {mode} B={sizes[0]}"] = chk
                    log(f"[{name}] {mode} B={sizes[0]} graph vs eager over {chk['steps']} steps: loss max rel "
                        f"{chk['loss_max_rel']:.2e}, end weights differ by {chk['weights_diff_rel_to_update']:.2e} "
                        "of the update")  # fmt: skip
                except Exception as e:  # noqa: BLE001
                    log(f"!! {name} {mode}: graph vs eager check failed: {e!r}")
                    res.setdefault("graph_vs_eager", {})[f"{name} {mode}"] = {"error": repr(e)}
                save()
                if cuda:
                    torch.cuda.empty_cache()
            for b in sizes:
                if C.time_left() < C.min_left(60):
                    log(
                        f"!! skipping {name} {mode} B={b}: {C.time_left():.0f} s left before the call's deadline"
                    )
                    res["runs"].append({"name": name, "mode": mode, "batch": b, "error": "skipped: deadline"})
                    continue
                try:
                    peak_reset()
                    r = steps_ours(
                        eng, ours, lcfg, mode, b, img, dev, rng, warm, iters, graph=kind == "graph"
                    )
                    row(name, mode, b, r.pop("ms"), peak(), trainable, **r)
                    ld = loader_rate(b, img)
                    res["runs"][-1]["loader"] = ld
                    log(f"   loader (CPU gather, uint8 cache): {ld['samples_per_s']:.0f} samples/s vs training "
                        f"{res['runs'][-1]['samples_per_s']:.0f} samples/s")  # fmt: skip
                except Exception as e:  # noqa: BLE001
                    log(f"!! {name} {mode} B={b} failed: {e!r}")
                    traceback.print_exc()
                    res["runs"].append({"name": name, "mode": mode, "batch": b, "error": repr(e)})
                    save()
                ours.zero_grad(set_to_none=True)
                if cuda:
                    torch.cuda.empty_cache()
        del eng

    # -- summary ---------------------------------------------------------------------------------
    log(
        f"\nSUMMARY {res['meta'].get('gpu', dev)} torch {res['meta']['torch']} transformers {res['meta']['transformers']}"
    )
    base = {
        (r["mode"], r["batch"]): r["samples_per_s"]
        for r in res["runs"]
        if r["name"] == "lerobot" and "samples_per_s" in r
    }
    for r in res["runs"]:
        if "samples_per_s" not in r:
            log(f"{r['name']:24s} {r['mode']:6s} B={r['batch']:2d} ERROR {r.get('error')}")
            continue
        ratio = (
            r["samples_per_s"] / base[(r["mode"], r["batch"])]
            if (r["mode"], r["batch"]) in base
            else float("nan")
        )
        log(f"{r['name']:24s} {r['mode']:6s} B={r['batch']:2d} step {r['step_ms']['p50']:7.1f} ms {r['samples_per_s']:7.1f} "
            f"samples/s x{ratio:4.2f}  MFU {r['mfu_989']:.1%} (989) {r['mfu_798']:.1%} (798)  peak {r['peak_MiB']:.0f} MiB"
            + (f"  data wait {r['data_wait_fraction']:.1%}" if "data_wait_fraction" in r else ""))  # fmt: skip
    return 0


def steps_lerobot(
    lr: Any, lcfg: Any, b: int, img: int, dev: torch.device, gen: torch.Generator, warm: int, iters: int
) -> list[float]:
    """The anchor bench's training step: forward, backward, clip, AdamW (lerobot's preset)."""
    opt = adamw([p for p in lr.parameters() if p.requires_grad], lcfg, fused=False)
    data = [lerobot_batch(b, img, dev, gen) for _ in range(2)]
    lr.train()

    def step(i: int) -> None:
        loss, _ = lr.forward(dict(data[i % 2]))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(lr.parameters(), lcfg.optimizer_grad_clip_norm)
        opt.step()
        opt.zero_grad()
        float(loss.detach())

    ms, _ = C.time_calls(step, warm, iters)
    return ms


def steps_ours(
    engine: Any, ours: Any, lcfg: Any, mode: str, b: int, img: int, dev: torch.device, rng: np.random.Generator,
    warm: int, iters: int, graph: bool = False,
) -> dict[str, Any]:  # fmt: skip
    """Our step fed from pinned host batches (next batch copied on a side stream during this step),
    then the same steps from one device-resident batch (the difference is the data wait). The flow
    noise and time are drawn before the step (outside a captured graph); ``graph``: the step
    (forward, backward, clip, AdamW) replays as one CUDA graph (``GraphedTrainStep``)."""
    from plug_vla.accel.graphed import GraphedTrainStep
    from plug_vla.heads.blocks import beta_sample

    cuda = dev.type == "cuda"
    stream = torch.cuda.Stream() if cuda else None
    trained = [p for p in ours.parameters() if p.requires_grad]
    opt = adamw(trained, lcfg, fused=cuda, capturable=graph and cuda)
    host = [host_batch(engine, b, img, rng, cuda) for _ in range(3)]
    resident = {k: v.to(dev) for k, v in host[0].items()}
    hc = engine.head.config

    loss_fn = engine_loss(engine, mode)
    step = GraphedTrainStep(
        loss_fn, trained, opt, clip_norm=lcfg.optimizer_grad_clip_norm, enabled=graph and cuda
    )

    def fetch(k: int) -> tuple[dict[str, torch.Tensor], Any]:
        if stream is None:
            return host[k % 3], None
        with torch.cuda.stream(stream):
            d = {n: v.to(dev, non_blocking=True) for n, v in host[k % 3].items()}
            ev = torch.cuda.Event()
            ev.record(stream)
        return d, ev

    def train_step(d: dict[str, torch.Tensor]) -> None:
        noise = torch.randn(b, engine.horizon, engine.a_dim, device=dev)
        t = beta_sample((b,), hc.time_alpha, hc.time_beta, dev) * (1.0 - hc.time_min) + hc.time_min
        float(step({**d, "noise": noise, "time": t}))

    nxt = [fetch(0)]

    def fed(i: int) -> None:
        d, ev = nxt[0]
        if ev is not None:
            torch.cuda.current_stream().wait_event(ev)
            for v in d.values():
                v.record_stream(torch.cuda.current_stream())
        nxt[0] = fetch(i + 1)  # the next batch's copy overlaps this step
        train_step(d)

    t = time.perf_counter()
    fed(-1)  # compiles (the first call of each shape) and, with ``graph``, captures
    first_s = time.perf_counter() - t
    ms, _ = C.time_calls(fed, warm, iters)
    ms_res, _ = C.time_calls(lambda i: train_step(resident), 1, max(iters // 2, 2))
    p_fed, p_res = C.pct(ms, 0.5), C.pct(ms_res, 0.5)
    return {"ms": ms, "first_step_s": first_s, "resident_step_ms": p_res,
            "data_wait_fraction": max(0.0, (p_fed - p_res) / p_fed)}  # fmt: skip


def engine_loss(engine: Any, mode: str) -> Any:
    """The engine's flow-matching loss of one device batch (noise and time drawn into it)."""

    def loss_fn(d: dict[str, torch.Tensor]) -> torch.Tensor:
        return engine.loss(d["images"], d["cmask"], d["ids"], d["tmask"], d["state"], d["actions"], d["is_pad"],
                           full=mode == "full", noise=d["noise"], time=d["time"])  # fmt: skip

    return loss_fn


def graph_vs_eager(
    engine: Any, ours: Any, lcfg: Any, mode: str, b: int, img: int, dev: torch.device, n: int = 4
) -> dict[str, Any]:
    """The same ``n`` steps (same batches, noise and time, fresh AdamW each) eagerly and replayed as
    one CUDA graph, from the same weights: their losses and the trained weights they end at. Says
    whether the timed graph computes the step it claims to (forward, backward, clip, update). The
    weights are put back afterwards."""
    from plug_vla.accel.graphed import GraphedTrainStep

    cuda = dev.type == "cuda"
    trained = [p for p in ours.parameters() if p.requires_grad]
    saved = [p.detach().clone() for p in trained]
    rng = np.random.default_rng(11)
    g = torch.Generator(device=dev).manual_seed(3)
    hc = engine.head.config
    data = []
    for _ in range(n):
        d = {k: v.to(dev) for k, v in host_batch(engine, b, img, rng, False).items()}
        d["noise"] = torch.randn(b, engine.horizon, engine.a_dim, device=dev, generator=g)
        u = torch.rand(b, device=dev, generator=g)  # any fixed time in [time_min, 1] will do
        d["time"] = u * (1.0 - hc.time_min) + hc.time_min
        data.append(d)

    loss_fn = engine_loss(engine, mode)

    def restore() -> None:
        with torch.no_grad():
            for p, v in zip(trained, saved, strict=True):
                p.copy_(v)

    def run(graph: bool) -> tuple[list[float], list[torch.Tensor]]:
        restore()
        opt = adamw(trained, lcfg, fused=cuda, capturable=graph and cuda)
        step = GraphedTrainStep(loss_fn, trained, opt, clip_norm=lcfg.optimizer_grad_clip_norm,
                                enabled=graph and cuda)  # fmt: skip
        losses = [float(step(d)) for d in data]
        ours.zero_grad(set_to_none=True)
        return losses, [p.detach().clone() for p in trained]

    try:
        le, pe = run(False)
        lg, pg = run(True)
    finally:
        restore()
    moved = sum(float((a.float() - s.float()).norm() ** 2) for a, s in zip(pe, saved, strict=True)) ** 0.5
    diff = sum(float((a.float() - c.float()).norm() ** 2) for a, c in zip(pe, pg, strict=True)) ** 0.5
    return {
        "steps": n,
        "loss_eager": le,
        "loss_graph": lg,
        "loss_max_rel": max(abs(x - y) / max(abs(x), 1e-12) for x, y in zip(le, lg, strict=True)),
        "update_norm_eager": moved,  # how far n eager steps moved the weights
        "weights_diff_rel_to_update": diff / max(moved, 1e-30),  # graph's end point vs eager's
    }


def C_norm(policy: Any, key: str, x: torch.Tensor) -> torch.Tensor:  # noqa: N802
    """lerobot's MEAN_STD normalization with the stats the importer carried over (for the parity row)."""
    st = C.synthetic_stats()[key]
    return (x - st["mean"].to(x.device)) / (st["std"].to(x.device) + 1e-8)


STAGE = ["setup"]

if __name__ == "__main__":
    try:
        sys.exit(main())
    except Exception:
        traceback.print_exc()
        sys.exit(3 if STAGE[0] == "setup" else 1)  # 3: failed before any timing (environment)
