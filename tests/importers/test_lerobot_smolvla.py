"""``plug-vla import lerobot``: a tiny SmolVLA built and saved by lerobot 0.6.1 itself, imported through
the CLI, predicts lerobot's action chunks (same inputs, same noise, float32), trains on lerobot's loss
and gradients, and the fast engine (plug_vla.accel.smolvla) computes the same function."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from plug_vla.core.config import ConfigError
from tests.backbones.vlm_util import save_tiny_pretrained
from tests.conftest import run_cli

IMG = (3, 24, 20)  # not the model's 32 px: lerobot's resize-with-pad runs (left/top black bars)
STATE, ACTION, CHUNK = 5, 3, 6
CAMS = ("observation.images.front", "observation.images.wrist")
TOL = 1e-5


def tiny_vlm(folder: Path) -> Path:
    """The tiny SmolVLM2 hub-layout folder, with the special-token names lerobot's SmolVLA reads."""
    save_tiny_pretrained("smolvlm", folder)
    cfg_path = folder / "tokenizer_config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["extra_special_tokens"] = {
        "fake_image_token": "<fake_token_around_image>",
        "image_token": "<image>",
        "end_of_utterance_token": "<end_of_utterance>",
        "global_image_token": "<global-img>",
    }
    cfg_path.write_text(json.dumps(cfg))
    return folder


@pytest.fixture(scope="module")
def lerobot_policy(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors
    from transformers.models.smolvlm import processing_smolvlm

    if processing_smolvlm.num2words is None:  # spells out video durations; images never use it
        processing_smolvlm.num2words = str
    root = tmp_path_factory.mktemp("lerobot_smolvla")
    vlm = tiny_vlm(root / "vlm")
    inputs = {k: PolicyFeature(type=FeatureType.VISUAL, shape=IMG) for k in CAMS}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(STATE,))
    cfg = SmolVLAConfig(
        vlm_model_name=str(vlm),
        load_vlm_weights=False,
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        num_steps=4,
        num_vlm_layers=2,
        max_state_dim=8,
        max_action_dim=6,
        resize_imgs_with_padding=(32, 32),
        tokenizer_max_length=12,
        input_features=inputs,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION,))},
        device="cpu",
        push_to_hub=False,
    )
    torch.manual_seed(0)
    policy = SmolVLAPolicy(cfg)
    with torch.no_grad():  # lerobot zero-inits nothing we rely on, but make every tensor count
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    g = torch.Generator().manual_seed(1)
    stats = {
        "observation.state": {
            "mean": torch.randn(STATE, generator=g),
            "std": torch.rand(STATE, generator=g) + 0.5,
        },
        "action": {"mean": torch.randn(ACTION, generator=g), "std": torch.rand(ACTION, generator=g) + 0.5},
    }
    pre, post = make_smolvla_pre_post_processors(cfg, dataset_stats=stats)
    src = root / "policy"
    policy.save_pretrained(src)
    pre.save_pretrained(src)
    post.save_pretrained(src)
    return {"src": src, "vlm": vlm, "root": root, "policy": policy.eval(), "pre": pre, "post": post}


@pytest.fixture(scope="module")
def imported(lerobot_policy: dict[str, Any]) -> Path:
    out = lerobot_policy["root"] / "ours"
    r = run_cli(
        "import", "lerobot", str(lerobot_policy["src"]), str(out), "--vlm", str(lerobot_policy["vlm"])
    )
    assert r.returncode == 0, r.stderr
    assert "flow head (pattern smolvla" in r.stdout
    return out


def sample(seed: int, b: int = 1) -> dict[str, Any]:
    g = torch.Generator().manual_seed(seed)
    return {
        "images": {k: torch.randint(0, 256, (b, *IMG), dtype=torch.uint8, generator=g) for k in CAMS},
        "state": torch.randn(b, STATE, generator=g) * 2,
        "actions": torch.randn(b, CHUNK, ACTION, generator=g),
        "noise": torch.randn(b, CHUNK, 6, generator=g),
        "time": torch.rand(b, generator=g) * 0.9 + 0.05,
    }


def lerobot_batch(s: dict[str, Any], tasks: list[str]) -> dict[str, Any]:
    batch: dict[str, Any] = {k: v.float() / 255.0 for k, v in s["images"].items()}
    batch.update({"observation.state": s["state"], "task": tasks})
    return batch


def test_imported_policy_predicts_lerobots_chunks(lerobot_policy: dict[str, Any], imported: Path) -> None:
    from plug_vla.accel.smolvla import SmolVLAEngine
    from plug_vla.compose.policy import VLAPolicy

    lr, pre, post = lerobot_policy["policy"], lerobot_policy["pre"], lerobot_policy["post"]
    ours = VLAPolicy.from_dir(imported)
    engine = SmolVLAEngine(ours, dtype=torch.float32)
    cfg = json.loads((imported / "config.json").read_text())
    assert cfg["head"]["pattern"] == "smolvla" and cfg["backbone"]["prefix"] == "smolvla"
    assert [layer.kind for layer in ours.head.layers] == ["joint", "cross"]
    tasks = ["pick up the red cube", "open the top drawer then close it and put the cup on the plate"]
    for seed, task in enumerate(tasks):
        s = sample(10 + seed)
        with torch.no_grad():
            ref = post(lr.predict_action_chunk(pre(lerobot_batch(s, [task])), noise=s["noise"].clone()))[
                0
            ].numpy()
        raw = {k: v[0].numpy() for k, v in s["images"].items()}
        got = ours.predict_action(
            {**raw, "observation.state": s["state"][0].numpy()}, task, noise=s["noise"].clone()
        )
        assert got.shape == ref.shape == (CHUNK, ACTION)
        np.testing.assert_allclose(got, ref, rtol=0, atol=TOL)
        assert np.abs(ref).max() > 0.1  # the comparison is not between near-zero chunks
        cams = {c.name: raw[c.key] for c in engine.cams}
        fast = engine.predict(cams, s["state"][0].numpy(), task, noise=s["noise"].clone())
        np.testing.assert_allclose(fast, ref, rtol=0, atol=TOL)
        hwc = {k: np.ascontiguousarray(v.transpose(1, 2, 0)) for k, v in cams.items()}
        np.testing.assert_allclose(
            engine.predict(hwc, s["state"][0].numpy(), task, noise=s["noise"].clone()), fast
        )
    # the same staged buffers (HWC, last holding tasks[1]'s ids) with the first instruction again
    again = engine.predict(hwc, s["state"][0].numpy(), tasks[0], noise=s["noise"].clone())
    first = ours.predict_action(
        {**raw, "observation.state": s["state"][0].numpy()}, tasks[0], noise=s["noise"].clone()
    )
    np.testing.assert_allclose(again, first, rtol=0, atol=TOL)
    assert np.abs(again - fast).max() > 1e-4  # the instruction changed the chunk
    other = engine.predict(cams, s["state"][0].numpy(), task)  # fresh noise: a different chunk
    assert np.abs(other - fast).max() > 1e-3


def test_imported_policy_trains_on_lerobots_loss_and_gradients(
    lerobot_policy: dict[str, Any], imported: Path
) -> None:
    """Same batch, noise and time: the loss and the gradients of the trained parameters agree."""
    from plug_vla.accel.smolvla import SmolVLAEngine
    from plug_vla.compose.policy import VLAPolicy
    from plug_vla.core.contracts import ActionTarget
    from plug_vla.heads.base import masked_mean

    lr, pre = lerobot_policy["policy"], lerobot_policy["pre"]
    ours = VLAPolicy.from_dir(imported)
    b, tasks = 2, ["pick up the red cube", "open the drawer"]
    s = sample(20, b)
    is_pad = torch.zeros(b, CHUNK, dtype=torch.bool)
    is_pad[1, 4:] = True
    batch = pre({**lerobot_batch(s, tasks), "action": s["actions"], "action_is_pad": is_pad})
    lr.train()
    lr.zero_grad()
    ref, _ = lr.forward(batch, noise=s["noise"].clone(), time=s["time"].clone())
    ref.backward()
    lr.eval()

    # our policy's own modules: backbone prefix + state token through the LM + the expert
    ours.train()
    raw = {k: v for k, v in s["images"].items()}
    obs, target = ours.embodiment.encode(
        {
            **raw,
            "observation.state": s["state"],
            "task": tasks,
            "action": s["actions"],
            "action_is_pad": is_pad,
        }
    )
    head = ours.head
    feats = ours.backbone.encode(obs, want_layer_kv=True)
    t = s["time"].view(b, 1, 1)
    x_t = t * s["noise"] + (1 - t) * target.actions
    v = head.smolvla_velocity(x_t, s["time"], head.smolvla_context(feats, obs.state))
    loss = masked_mean(
        (v - (s["noise"] - target.actions)) ** 2, ActionTarget(target.actions, is_pad, target.dim_mask)
    )
    loss.backward()
    assert abs(loss.item() - ref.item()) < TOL * max(1.0, ref.item())

    pairs = {
        "model.state_proj.weight": head.state_proj.weight,
        "model.action_in_proj.weight": head.action_in.weight,
        "model.vlm_with_expert.lm_expert.layers.0.self_attn.k_proj.weight": head.layers[0].k.weight,
        "model.vlm_with_expert.lm_expert.layers.1.self_attn.v_proj.weight": head.layers[1].prefix_kv.v.weight,
        "model.vlm_with_expert.lm_expert.layers.1.mlp.down_proj.weight": head.layers[1].mlp.down.weight,
    }
    named = dict(lr.named_parameters())
    for name, p in pairs.items():
        assert p.grad is not None and named[name].grad is not None, name
        torch.testing.assert_close(p.grad, named[name].grad, rtol=1e-4, atol=1e-6, msg=name)

    # the engine's loss (frozen-VLM split and the full joint pass) is the same number
    engine = SmolVLAEngine(ours, dtype=torch.float32)
    rows = [engine.tokens(task) for task in tasks]
    ids = torch.tensor([r[0] for r in rows])
    tmask = torch.arange(engine.text_len)[None] < torch.tensor([r[1] for r in rows])[:, None]
    images = torch.stack([s["images"][c.key] for c in engine.cams], 1)
    for full in (False, True):
        got = engine.loss(
            images, torch.ones(b, len(CAMS), dtype=torch.bool), ids, tmask, s["state"], s["actions"], is_pad,
            full=full, noise=s["noise"].clone(), time=s["time"].clone(),
        )  # fmt: skip
        assert abs(got.item() - ref.item()) < TOL * max(1.0, ref.item()), (full, got.item(), ref.item())


def test_import_refuses_what_it_cannot_reproduce(lerobot_policy: dict[str, Any], tmp_path: Path) -> None:
    from plug_vla.importers.lerobot_smolvla import import_smolvla

    src = tmp_path / "src"
    src.mkdir()
    cfg = json.loads((lerobot_policy["src"] / "config.json").read_text())
    for name in ("model.safetensors", "policy_preprocessor.json"):
        (src / name).symlink_to(lerobot_policy["src"] / name)
    (src / "config.json").write_text(json.dumps({**cfg, "vlm_model_name": str(tmp_path / "nowhere")}))
    with pytest.raises(ConfigError, match="--vlm"):
        import_smolvla(src, tmp_path / "out")
    (src / "config.json").write_text(json.dumps({**cfg, "add_image_special_tokens": True}))
    with pytest.raises(ConfigError, match="add_image_special_tokens"):
        import_smolvla(src, tmp_path / "out")
    (src / "config.json").write_text(json.dumps({**cfg, "type": "pi0"}))
    with pytest.raises(ConfigError, match="smolvla"):
        import_smolvla(src, tmp_path / "out")
    with pytest.raises(FileNotFoundError, match="not a lerobot policy directory"):
        import_smolvla(tmp_path / "missing", tmp_path / "out")


def test_import_help_names_what_it_needs(capsys: pytest.CaptureFixture[str]) -> None:
    from plug_vla.cli import main

    with pytest.raises(SystemExit) as e:
        main(["import", "lerobot", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "--vlm" in out and "policy_preprocessor.json" in out and "SmolVLA" in out


def test_engine_chunk_makes_no_host_copies(imported: Path) -> None:
    """CUDA graphs refuse host-to-device copies and host syncs during capture: the chunk path must
    create no tensor from Python data (``lift_fresh``) and read none back (``_local_scalar_dense``).
    (Checked here on the CPU by the ops dispatched; CI has no GPU.)"""
    from torch.utils._python_dispatch import TorchDispatchMode

    from plug_vla.accel.smolvla import SmolVLAEngine
    from plug_vla.compose.policy import VLAPolicy

    engine = SmolVLAEngine(VLAPolicy.from_dir(imported), dtype=torch.float32)
    s = sample(30)
    cams = {c.name: s["images"][c.key][0].numpy() for c in engine.cams}
    engine.stage(cams, s["state"][0].numpy(), "pick up the red cube")
    ops: list[str] = []

    class Record(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
            ops.append(str(func))
            return func(*args, **(kwargs or {}))

    with torch.no_grad(), Record():
        engine.run_static()
    assert len(ops) > 100  # the chunk really ran under the recorder
    bad = sorted({op for op in ops if "lift_fresh" in op or "_local_scalar_dense" in op or "item" in op})
    assert bad == [], bad


def test_engine_two_part_chunk_computes_the_same_chunk(imported: Path) -> None:
    """What ``capture`` records for ``predict`` is two parts, vision (from the uploaded frames into a
    static buffer) and the rest (from it), with the instruction, state and noise staged between.
    Replayed here by running the two parts directly (no CUDA graphs on the CPU): the same chunks as
    the one-part path, instruction changes included."""
    from types import SimpleNamespace

    from plug_vla.accel.smolvla import ChunkGraphs, SmolVLAEngine
    from plug_vla.compose.policy import VLAPolicy

    ours = VLAPolicy.from_dir(imported)
    whole, parts = SmolVLAEngine(ours, dtype=torch.float32), SmolVLAEngine(ours, dtype=torch.float32)
    for i, task in enumerate(["pick up the red cube", "open the drawer", "pick up the red cube"]):
        s = sample(50 + i)
        cams = {c.name: s["images"][c.key][0].numpy() for c in whole.cams}
        args = (cams, s["state"][0].numpy(), task)
        ref = whole.predict(*args, noise=s["noise"].clone())
        if parts.graph is None:
            parts.stage(*args)
            parts.graph = ChunkGraphs(
                SimpleNamespace(replay=parts.run_vision), SimpleNamespace(replay=parts.run_rest)
            )
        np.testing.assert_array_equal(parts.predict(*args, noise=s["noise"].clone()), ref)


def test_engine_stage_scope_computes_the_same_chunk(imported: Path) -> None:
    """``compile_scope="stage"`` runs the same layer functions as one function per stage (what
    inductor then fuses across layers): the same chunk, exactly when eager, and through dynamo's
    full-graph trace (``aot_eager``: the tracing and autograd split inductor would get, without
    compiling kernels) to float32 rounding."""
    from plug_vla.accel.smolvla import SmolVLAEngine
    from plug_vla.compose.policy import VLAPolicy

    ours = VLAPolicy.from_dir(imported)
    s = sample(40)
    cams = {c.name: s["images"][c.key][0].numpy() for c in SmolVLAEngine(ours, dtype=torch.float32).cams}
    args = (cams, s["state"][0].numpy(), "pick up the red cube")
    layer = SmolVLAEngine(ours, dtype=torch.float32).predict(*args, noise=s["noise"].clone())
    from torch._dynamo.utils import counters

    stage = SmolVLAEngine(ours, dtype=torch.float32, compile_scope="stage")
    np.testing.assert_array_equal(stage.predict(*args, noise=s["noise"].clone()), layer)
    torch._dynamo.reset()
    counters.clear()
    traced = SmolVLAEngine(
        ours, dtype=torch.float32, compile=True, compile_scope="stage", compile_backend="aot_eager"
    )
    np.testing.assert_allclose(traced.predict(*args, noise=s["noise"].clone()), layer, rtol=0, atol=TOL)
    # one graph per stage (vision tower, LLM prefix, velocity), traced whole: no per-layer graphs
    assert counters["stats"]["unique_graphs"] == 3, dict(counters["stats"])
    with pytest.raises(ValueError, match="compile_scope"):
        SmolVLAEngine(ours, dtype=torch.float32, compile_scope="model")


def test_engine_expert_attention_backend_is_a_compiled_constant(imported: Path) -> None:
    """``expert_attention`` picks the SDPA backend of the expert layers (the denoising loop): the
    same chunk through the math kernel, traced whole by dynamo with the choice inside the graph;
    an unknown backend is refused by name."""
    from plug_vla.accel.smolvla import SmolVLAEngine
    from plug_vla.compose.policy import VLAPolicy

    ours = VLAPolicy.from_dir(imported)
    s = sample(41)
    cams = {c.name: s["images"][c.key][0].numpy() for c in SmolVLAEngine(ours, dtype=torch.float32).cams}
    args = (cams, s["state"][0].numpy(), "pick up the red cube")
    ref = SmolVLAEngine(ours, dtype=torch.float32).predict(*args, noise=s["noise"].clone())
    math_ = SmolVLAEngine(ours, dtype=torch.float32, expert_attention=("math",))
    np.testing.assert_allclose(math_.predict(*args, noise=s["noise"].clone()), ref, rtol=0, atol=TOL)
    torch._dynamo.reset()
    traced = SmolVLAEngine(ours, dtype=torch.float32, compile=("expert",), compile_backend="aot_eager",
                           expert_attention=("math",))  # fmt: skip
    np.testing.assert_allclose(traced.predict(*args, noise=s["noise"].clone()), ref, rtol=0, atol=TOL)
    with pytest.raises(ValueError, match="'tensorrt'"):
        SmolVLAEngine(ours, dtype=torch.float32, expert_attention=("tensorrt",))


def test_engine_expert_kernels_compute_the_same_chunk(imported: Path) -> None:
    """``expert_kernels="triton"`` (plug_vla.accel.kernels; on the CPU their PyTorch reference, the
    Triton code itself in tests/accel/test_kernels.py): the same chunk here (6-step chunk, unexpanded
    grouped K/V, the (B, P) mask), with ``llm_kernels`` too, also traced whole by dynamo with the
    custom ops in the graph; refused for training and beside ``expert_attention``."""
    from plug_vla.accel.smolvla import SmolVLAEngine
    from plug_vla.compose.policy import VLAPolicy
    from plug_vla.core.contracts import ContractError

    ours = VLAPolicy.from_dir(imported)
    s = sample(42)
    ref_engine = SmolVLAEngine(ours, dtype=torch.float32)
    cams = {c.name: s["images"][c.key][0].numpy() for c in ref_engine.cams}
    args = (cams, s["state"][0].numpy(), "pick up the red cube")
    ref = ref_engine.predict(*args, noise=s["noise"].clone())
    fast = SmolVLAEngine(ours, dtype=torch.float32, expert_kernels="triton")
    np.testing.assert_allclose(fast.predict(*args, noise=s["noise"].clone()), ref, rtol=0, atol=TOL)
    both = SmolVLAEngine(ours, dtype=torch.float32, expert_kernels="triton", llm_kernels=True)
    np.testing.assert_allclose(both.predict(*args, noise=s["noise"].clone()), ref, rtol=0, atol=TOL)
    attn_only = SmolVLAEngine(ours, dtype=torch.float32, expert_kernels="triton-attn")
    np.testing.assert_allclose(attn_only.predict(*args, noise=s["noise"].clone()), ref, rtol=0, atol=TOL)
    torch._dynamo.reset()
    traced = SmolVLAEngine(ours, dtype=torch.float32, expert_kernels="triton", llm_kernels=True,
                           compile=("expert", "llm"), compile_scope="stage", compile_backend="aot_eager")  # fmt: skip
    np.testing.assert_allclose(traced.predict(*args, noise=s["noise"].clone()), ref, rtol=0, atol=TOL)
    for engine in (fast, SmolVLAEngine(ours, dtype=torch.float32, llm_kernels=True)):
        with pytest.raises(ContractError, match="inference"):
            engine.loss(*[torch.zeros(1)] * 7)
    with pytest.raises(ValueError, match="'cutlass'"):
        SmolVLAEngine(ours, dtype=torch.float32, expert_kernels="cutlass")
    with pytest.raises(ValueError, match="expert_attention"):
        SmolVLAEngine(ours, dtype=torch.float32, expert_kernels="triton", expert_attention=("math",))


def test_engine_training_step_is_capturable_and_packs_frozen_weights_once(imported: Path) -> None:
    """What ``GraphedTrainStep`` captures on the GPU: the engine's loss (noise and time given),
    backward and the gradient clip create no tensor from Python data and read nothing back. With the
    VLM frozen its packed weights are built once and reused, and rebuilt when a weight changes."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from plug_vla.accel.smolvla import SmolVLAEngine
    from plug_vla.compose.policy import VLAPolicy

    ours = VLAPolicy.from_dir(imported)
    for n, p in ours.named_parameters():
        p.requires_grad_(n.startswith("head."))
    trained = [p for p in ours.parameters() if p.requires_grad]
    engine = SmolVLAEngine(ours, dtype=torch.float32)
    b, s = 2, sample(41, 2)
    rows = [engine.tokens(t) for t in ("pick up the red cube", "open the drawer")]
    d = {
        "images": torch.stack([s["images"][c.key] for c in engine.cams], 1),
        "cmask": torch.ones(b, len(engine.cams), dtype=torch.bool),
        "ids": torch.tensor([r[0] for r in rows]),
        "tmask": torch.arange(engine.text_len)[None] < torch.tensor([r[1] for r in rows])[:, None],
        "state": s["state"], "actions": s["actions"], "is_pad": torch.zeros(b, CHUNK, dtype=torch.bool),
        "noise": s["noise"], "time": s["time"],
    }  # fmt: skip

    def step() -> torch.Tensor:
        loss = engine.loss(d["images"], d["cmask"], d["ids"], d["tmask"], d["state"], d["actions"], d["is_pad"],
                           noise=d["noise"], time=d["time"])  # fmt: skip
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trained, 1.0, foreach=True)
        return loss.detach()

    first = step()
    cached = dict(engine._pack_cache)
    assert len(cached) > 20  # vision and LLM packs (the expert's are trained: never cached)
    ops: list[str] = []

    class Record(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
            ops.append(str(func))
            return func(*args, **(kwargs or {}))

    ours.zero_grad(set_to_none=True)
    with Record():
        again = step()
    assert torch.equal(again, first)
    assert any("backward" in op for op in ops) and len(ops) > 200  # the backward ran under the recorder
    bad = sorted({op for op in ops if "lift_fresh" in op or "_local_scalar_dense" in op or "item" in op})
    assert bad == [], bad
    assert all(engine._pack_cache[k][1] is v[1] for k, v in cached.items())  # reused, not rebuilt
    with torch.no_grad():  # a frozen weight changes (a checkpoint load, say): its packs follow
        ours.backbone.language_model.layers[0].mlp.down_proj.weight.mul_(3.0)
    changed = step()
    fresh = SmolVLAEngine(ours, dtype=torch.float32).loss(
        d["images"], d["cmask"], d["ids"], d["tmask"], d["state"], d["actions"], d["is_pad"],
        noise=d["noise"], time=d["time"],
    )  # fmt: skip
    assert abs(float(changed) - float(first)) > 1e-6
    torch.testing.assert_close(changed, fresh.detach(), rtol=0, atol=1e-6)
