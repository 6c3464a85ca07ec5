"""The generic fast path (plug_vla/accel/generic.py) on the CPU, and the ``accel:`` section.

Why these checks: the fast path is the policy's own modules compiled in place, so the chunk
``predict_action`` returns must not change (float32, atol 1e-5) for the tiny timm backbone with each
head, and ``mode: off`` must give back the eager modules. ``torch.compile`` runs with
``backend="aot_eager"``: dynamo traces every part as on the GPU, without inductor's C++ compile.
Dynamo's own counters show the compiled path really ran (a wrapper that silently called the eager
method would pass an equality test alone). CUDA graphs need a GPU: here only their resolution
(which part would be graphed, which falls back and why) is checked, on a policy not run.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import torch._dynamo

from plug_vla.accel.config import AccelConfig, accel_config, parse_overrides
from plug_vla.accel.generic import MARK, accelerate, apply_accel, policy_parts, remove_accel
from plug_vla.core.config import ConfigError
from tests.serve.conftest import make_obs, synthetic_stats

HEADS = ["oft", "fast", "flow", "gr00t"]
INSTRUCTION = "pick up the red cube"
COMPILE = AccelConfig(mode="compile", backend="aot_eager")


@pytest.fixture(autouse=True, scope="module")
def _quiet_dynamo_trace() -> Any:
    """torch's structured-trace logger is at DEBUG and propagates: under pytest's log capture every
    traced frame would be formatted (minutes on 2 cores). Not propagated while these tests run."""
    trace = logging.getLogger("torch.__trace")
    before = trace.propagate
    trace.propagate = False
    yield
    trace.propagate = before


def tiny_policy(head: str, accel: dict[str, Any] | None = None) -> Any:
    """timm tiny + ``head`` tiny on demo_arm at 32 px, random init; FAST's tokenizer fitted."""
    from plug_vla.compose.build import build_policy

    recipe: dict[str, Any] = {
        "backbone": {"name": "timm", "preset": "tiny"},
        "head": {"name": head, "preset": "tiny", "horizon": 4},
        "embodiment": {"name": "demo_arm", "image_size": 32},
    }
    if accel is not None:
        recipe["accel"] = accel
    torch.manual_seed(0)
    policy = build_policy(recipe, stats=synthetic_stats()).eval()
    if policy.head.needs_fit:
        g = torch.Generator().manual_seed(1)
        policy.head.fit((torch.rand(256, 4, policy.head.action_dim, generator=g) - 0.5) * 1.5)
    return policy


def chunk(
    policy: Any, obs: dict[str, np.ndarray], noise: torch.Tensor, text: str = INSTRUCTION
) -> np.ndarray:
    return policy.predict_action(obs, text, noise=noise)


def fast_ids(policy: Any, obs: dict[str, np.ndarray]) -> list[list[int]]:
    """The FAST head's greedy ids: a random-init decoder rarely ends a valid chunk (the chunk is then
    its fallback), so the token sequence itself is what the compiled decode loop must reproduce."""
    o = policy.embodiment.encode_env(obs, INSTRUCTION)
    with torch.no_grad():
        return policy.head.generate(policy.backbone.encode(o), o)


def wrapper_fns(policy: Any) -> dict[str, Any]:
    return {getattr(v, MARK)[0]: v for m in policy.modules() for v in vars(m).values() if hasattr(v, MARK)}


def wrappers(policy: Any) -> list[str]:
    return [
        f"{type(m).__name__}.{a}" for m in policy.modules() for a, v in vars(m).items() if hasattr(v, MARK)
    ]


@pytest.mark.parametrize("head", HEADS)
def test_compiled_chunk_equals_eager(head: str) -> None:
    policy = tiny_policy(head)
    obs = make_obs(policy.embodiment, np.random.default_rng(0))
    noise = torch.randn(1, 4, policy.head.action_dim, generator=torch.Generator().manual_seed(5))
    eager = chunk(policy, obs, noise)
    eager_ids = fast_ids(policy, obs) if head == "fast" else None

    if head == HEADS[0]:  # a new policy reuses the last one's graphs (weights are graph inputs)
        torch._dynamo.reset()
    frames = torch._dynamo.utils.counters["frames"]["ok"]
    report = apply_accel(policy, COMPILE, "cpu")
    assert {p.applied for p in report.parts} == {"compile"}, str(report)
    assert {"backbone.vision", "backbone.text"} <= {p.name for p in report.parts}
    installed = wrapper_fns(policy)
    assert len(installed) == len(report.parts)
    fast = chunk(policy, obs, noise)
    never = [n for n, fn in installed.items() if fn.calls == 0]
    assert never == [], f"declared parts predict_action never called: {never}"
    if head == HEADS[0]:  # the wrappers run dynamo's code, not the eager methods (shared by every part)
        compiled_frames = torch._dynamo.utils.counters["frames"]["ok"] - frames
        assert compiled_frames >= len(report.parts), f"dynamo compiled {compiled_frames} frames: {report}"
    np.testing.assert_allclose(fast, eager, rtol=0, atol=1e-5)
    if eager_ids is not None:
        assert len(eager_ids[0]) > 1, "the decode loop must run several steps for this check to mean anything"
        assert fast_ids(policy, obs) == eager_ids
    if head != "fast":  # static parts' promise: another instruction (same batch) compiles nothing new
        graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
        chunk(policy, obs, noise, "pick up the blue cube")
        assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs

    off = apply_accel(policy, AccelConfig(mode="off"), "cpu")
    assert {p.applied for p in off.parts} == {"eager"} and wrappers(policy) == []
    np.testing.assert_array_equal(chunk(policy, obs, noise), eager)


def test_auto_is_off_on_the_cpu_and_graph_falls_back_part_by_part() -> None:
    policy = tiny_policy("flow")
    auto = apply_accel(policy, AccelConfig(), "cpu")
    assert auto.resolved == "off" and {p.applied for p in auto.parts} == {"eager"} and wrappers(policy) == []
    graph = apply_accel(policy, AccelConfig(mode="graph"), "cpu")  # resolution only: nothing is run
    assert {p.applied for p in graph.parts} == {"compile"}
    assert all("CUDA graphs need a CUDA device" in p.why for p in graph.parts), str(graph)
    assert remove_accel(policy) == len(graph.parts) and wrappers(policy) == []


def test_auto_on_cuda_graphs_static_parts_and_compiles_the_rest() -> None:
    """What auto would take on a GPU (the CPU policy is only inspected, never called): every declared
    static part graphed, FAST's token step compiled with the reason it cannot be graphed."""
    policy = tiny_policy("fast")
    report = apply_accel(policy, AccelConfig(), "cuda")
    got = {p.name: (p.applied, p.why) for p in report.parts}
    assert got["backbone.vision"][0] == got["head.memory"][0] == "graph"
    assert got["head.decode_step"][0] == "compile" and "KV cache grows" in got["head.decode_step"][1]
    skipped = apply_accel(policy, AccelConfig(skip=("backbone.*",)), "cuda")
    assert [p.name for p in skipped.parts if p.applied == "eager"] == ["backbone.vision", "backbone.text"]
    assert all(p.why == "accel.skip" for p in skipped.parts if p.applied == "eager")
    remove_accel(policy)


def test_every_head_declares_its_hot_methods() -> None:
    parts = {h: policy_parts(tiny_policy(h)) for h in HEADS}
    assert {n: (p.method, p.static) for n, p in parts["flow"].items() if n.startswith("head.")} == {
        "head.prefix_kv": ("prefix_kv", True),
        "head.denoise_step": ("velocity", True),
    }
    assert parts["oft"]["head.decode"].method == "predict"
    assert parts["gr00t"]["head.denoise_step"].method == "velocity"
    assert not parts["fast"]["head.decode_step"].static


def test_section_is_read_from_the_saved_recipe_and_overridden(tmp_path: Path) -> None:
    from plug_vla.compose.policy import VLAPolicy

    saved = tiny_policy("oft", accel={"mode": "compile", "backend": "aot_eager"}).save_policy_dir(
        tmp_path / "p"
    )
    policy = VLAPolicy.from_dir(saved)
    report = accelerate(policy, {}, "cpu", echo=None)
    assert report is not None and report.resolved == "compile"
    lines: list[str] = []
    report = accelerate(policy, parse_overrides(["accel.mode=off"]), "cpu", echo=lines.append)
    assert report is not None and report.resolved == "off" and wrappers(policy) == []
    assert lines[0] == "accel: mode=off -> off on cpu"


@pytest.mark.parametrize(
    ("values", "names"),
    [
        ({"mode": "fast"}, "accel.mode: 'fast' is not one of ['auto', 'off', 'compile', 'graph']"),
        ({"kernels": "cuda"}, "accel.kernels"),
        ({"mod": "off"}, "accel.mod: unknown key for AccelConfig. Did you mean 'mode'?"),
        ({"mode": "graph", "backend": "aot_eager"}, "accel.mode=graph"),
        ({"skip": "backbone"}, "accel.skip"),
    ],
)
def test_config_errors_name_the_key(values: dict[str, Any], names: str) -> None:
    with pytest.raises(ConfigError, match=names.replace("[", r"\[").replace("?", r"\?").replace(".", r"\.")):
        accel_config({"accel": values})


def test_overrides_and_kernels_errors() -> None:
    over = parse_overrides(["mode=off", "accel.skip=[head.decode]"])
    assert over == {"mode": False, "skip": ["head.decode"]}  # YAML's `off`: bound as "off"
    assert accel_config(None, over) == AccelConfig(mode="off", skip=("head.decode",))
    with pytest.raises(ConfigError, match="--accel 'graph': expected KEY=VALUE"):
        parse_overrides(["graph"])
    import os

    if os.environ.get("TRITON_INTERPRET") != "1":
        with pytest.raises(ConfigError, match="accel.kernels=triton: the Triton kernels need a CUDA device"):
            apply_accel(tiny_policy("oft"), AccelConfig(kernels="triton"), "cpu")


@pytest.mark.parametrize(
    "argv",
    [
        ["serve", "no/such/policy", "--accel", "mode=fast"],
        ["predict", "no/such/policy", "--accel", "mode=fast"],
    ],
)
def test_cli_refuses_a_bad_accel_before_loading(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    from plug_vla.cli.main import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "accel.mode: 'fast' is not one of" in err and "no/such/policy" not in err


def test_eval_and_train_bind_the_section(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from plug_vla.cli.main import main
    from plug_vla.compose.recipes import compose_recipe, resolve
    from plug_vla.training.validate import check_recipe

    saved = tiny_policy("oft").save_policy_dir(tmp_path / "p")
    assert main(["eval", str(saved), "sim=mujoco", "accel.mode=fast"]) == 2
    assert "accel.mode: 'fast' is not one of" in capsys.readouterr().err
    with pytest.raises(ConfigError, match=r"accel\.mode: 'fast'"):
        check_recipe(resolve(compose_recipe("demo/pick", ["accel.mode=fast"])))
    checked = check_recipe(resolve(compose_recipe("demo/pick", ["accel.mode=compile"])))
    assert checked.sections["accel"] == AccelConfig(mode="compile")
