"""Shared importer fixtures: the committed StarVLA QwenOFT fixture imported through the CLI once."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import REPO

STARVLA = REPO / "tests" / "fixtures" / "starvla"  # made by StarVLA's own code: make_fixture.py there


@pytest.fixture(scope="session")
def starvla_policy_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A plug_vla policy directory imported by ``plug-vla import starvla`` (the CLI's own entry point,
    in this process: no second torch start-up) from the tiny StarVLA QwenOFT run in
    tests/fixtures/starvla; eval / serve / predict / train load it like any policy directory."""
    from plug_vla.cli.main import main

    out = tmp_path_factory.mktemp("starvla_import") / "policy"
    rc = main(
        ["import", "starvla", str(STARVLA / "run"), str(out), "--base-vlm", str(STARVLA / "Qwen3-VL-tiny")]
    )
    assert rc == 0 and (out / "config.json").is_file(), f"plug-vla import starvla exited {rc}"
    return out
