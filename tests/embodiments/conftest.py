"""Tiny LeRobot datasets (lerobot's own writer) per embodiment, written once per session."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from plug_vla.core.registry import EMBODIMENTS
from plug_vla.embodiments.base import Embodiment

# registered embodiments that need a simulator's data (their own tests cover them) or a spec
SKIP = {"demo_arm", "maniskill_panda", "custom"}
HORIZON = 4


def tiny(name: str, **over: Any) -> Embodiment:
    """A registered embodiment with 16x16 cameras and a short chunk, as the tiny datasets store them."""
    cls = EMBODIMENTS.get(name)
    probe = cls(cls.Config())
    cfg = cls.Config(image_shapes={c.name: [3, 16, 16] for c in probe.cameras()}, horizon=HORIZON, **over)
    return cls(cfg)


@pytest.fixture(scope="session")
def dataset_for(tmp_path_factory: pytest.TempPathFactory) -> Callable[[Embodiment, str], Path]:
    """embodiment, tag -> root of a 2-episode x 10-frame dataset in its schema (cached per tag)."""
    from plug_vla.data.synthetic import write_synthetic_dataset

    cache: dict[str, Path] = {}

    def make(emb: Embodiment, tag: str) -> Path:
        if tag not in cache:
            root = tmp_path_factory.mktemp(tag) / "ds"
            cache[tag] = write_synthetic_dataset(emb, root, episodes=2, frames=10)
        return cache[tag]

    return make
