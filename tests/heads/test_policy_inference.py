"""Flow heads inside a real policy: one backbone pass per predicted chunk, however many denoising steps.

The policy is built from the demo recipe (tiny presets) exactly as ``plug-vla train`` builds it; the
backbone's ``encode`` and its vision tower are counted, and so is the head's velocity network.
"""

from __future__ import annotations

from typing import Any

import pytest
import torch
from torch import nn

from plug_vla.compose.build import build_policy
from plug_vla.compose.recipes import compose_recipe, resolve
from plug_vla.core.contracts import Observation

CASES = [
    ("timm", "flow", []),
    ("timm", "gr00t", []),
    ("smolvlm", "flow", ["head.attend=layer_kv", "head.pattern=cross_self"]),
    ("qwen3_vl", "gr00t", []),
]
STEPS = {"flow": 7, "gr00t": 5}  # not the defaults, so a count of steps cannot pass by accident


def policy_for(backbone: str, head: str, extra: list[str]) -> Any:
    over = [
        f"backbone={backbone}",
        "backbone.preset=tiny",
        f"head={head}",
        "head.preset=tiny",
        f"head.num_steps={STEPS[head]}",
        *extra,
    ]
    torch.manual_seed(0)
    return build_policy(resolve(compose_recipe("demo/pick", over))).eval()


def observation(policy: Any, b: int = 2) -> Observation:
    schema = policy.embodiment.schema
    g = torch.Generator().manual_seed(0)
    images = {
        c.name: torch.randint(0, 256, (b, *c.shape), generator=g, dtype=torch.uint8) for c in schema.cameras
    }
    return Observation(
        images=images,
        image_masks={c.name: torch.ones(b, dtype=torch.bool) for c in schema.cameras},
        state=torch.randn(b, schema.state_dim, generator=g),
        instruction=("pick up the red cube", "pick up the blue cube")[:b],
    )


VISION = {"smolvlm": "vision_model", "qwen3_vl": "visual"}


def vision_tower(backbone: Any, name: str) -> nn.Module:
    """The module every camera image goes through (timm: all cameras in one batched call)."""
    return backbone.vision if name == "timm" else getattr(backbone.vlm.model, VISION[name])


@pytest.mark.parametrize(("backbone", "head", "extra"), CASES, ids=[f"{b}-{h}" for b, h, _ in CASES])
def test_backbone_runs_once_per_prediction(backbone: str, head: str, extra: list[str]) -> None:
    policy = policy_for(backbone, head, extra)
    obs = observation(policy)
    calls = {"encode": 0, "vision": 0, "language": 0, "velocity": 0}
    encode = policy.backbone.encode

    def counted_encode(*a: Any, **kw: Any) -> Any:
        calls["encode"] += 1
        return encode(*a, **kw)

    velocity = policy.head.velocity

    def counted_velocity(*a: Any, **kw: Any) -> Any:
        calls["velocity"] += 1
        return velocity(*a, **kw)

    policy.backbone.encode = counted_encode  # type: ignore[method-assign]
    policy.head.velocity = counted_velocity  # type: ignore[method-assign]
    vision_tower(policy.backbone, backbone).register_forward_hook(
        lambda *_: calls.__setitem__("vision", calls["vision"] + 1)
    )
    language = policy.backbone.text if backbone == "timm" else policy.backbone.language_model
    language.register_forward_hook(lambda *_: calls.__setitem__("language", calls["language"] + 1))
    for n in (1, 2, 3):
        chunk = policy.predict_chunk(obs, generator=torch.Generator().manual_seed(n))
        assert chunk.actions.shape == (2, policy.head.horizon, policy.embodiment.schema.action_dim)
        assert torch.isfinite(chunk.actions).all()
        assert calls["encode"] == n, "the backbone ran more than once for one chunk"
        assert calls["vision"] == n, "the vision tower ran more than once for one chunk"
        assert calls["language"] == n, "the text encoder / LLM ran more than once for one chunk"
        assert calls["velocity"] == n * STEPS[head]
