"""A 2-step training run through the CLI for every backbone, with ``oft`` and with ``flow``, on the
recorded demo dataset (tiny presets), then the policy directory loads back and predicts.

The runs go through ``plug_vla.cli.main`` in this process (argument parsing, recipe composition,
preflight, Lightning, policy directory: the same code path as the ``plug-vla`` executable) because
ten fresh interpreters would cost minutes of imports on a 2-core CI machine; test_cli.py covers the
executable itself. With a VLM the flow expert reads the backbone's per-layer K/V (``layer_kv``), so
the policy's ``want_layer_kv`` plumbing is exercised too.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from plug_vla.cli import main
from plug_vla.compose.policy import VLAPolicy
from plug_vla.core.contracts import Observation
from plug_vla.core.registry import BACKBONES

CASES = [(b, h) for b in BACKBONES.names() for h in ("oft", "flow")]


@pytest.fixture(autouse=True)
def _restore_threads() -> Iterator[None]:
    """The recipe's ``run.threads`` sets torch's thread count for the process; put it back."""
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize(("backbone", "head"), CASES, ids=[f"{b}-{h}" for b, h in CASES])
def test_two_step_training_through_the_cli(
    backbone: str, head: str, tiny_demo_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    extra = ["head.attend=layer_kv"] if head == "flow" and backbone != "timm" else []
    rc = main(
        [
            "train",
            "demo/pick",
            f"backbone={backbone}",
            "backbone.preset=tiny",
            f"head={head}",
            "head.preset=tiny",
            *extra,
            f"++data.datasets=[{{root: '{tiny_demo_dataset}', repo_id: local/demo_pick}}]",
            f"++run.dir='{run}'",
            "trainer.max_steps=2",
            "data.batch_size=4",
            "trainer.enable_progress_bar=false",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0, out[-2000:]
    result = json.loads((run / "result.json").read_text())
    assert result["steps"] == 2
    assert math.isfinite(result["metrics"]["train/loss"])
    policy = VLAPolicy.from_dir(run / "policy")  # manifest verified, every weight present (strict)
    assert policy.meta.backbone["name"] == backbone and policy.meta.head["name"] == head
    schema = policy.embodiment.schema
    g = torch.Generator().manual_seed(0)
    obs = Observation(
        images={
            c.name: torch.randint(0, 256, (1, *c.shape), generator=g, dtype=torch.uint8)
            for c in schema.cameras
        },
        image_masks={c.name: torch.ones(1, dtype=torch.bool) for c in schema.cameras},
        state=torch.zeros(1, schema.state_dim),
        instruction=("pick up the red cube",),
    )
    chunk = policy.predict_chunk(obs, generator=g)
    assert chunk.actions.shape == (1, policy.head.horizon, schema.action_dim)
    assert torch.isfinite(chunk.actions).all()
