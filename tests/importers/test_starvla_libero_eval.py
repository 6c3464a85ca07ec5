"""``plug-vla eval <imported tiny StarVLA policy> sim=libero`` runs StarVLA's LIBERO client protocol.

The policy directory is ``plug-vla import starvla``'s output for the tiny QwenOFT run made by StarVLA's
own code (tests/fixtures/starvla): its recipe carries ``sim: {name: libero, protocol: starvla}``, so the
command line names no protocol. One short LIBERO-Goal episode (two chunks); the checks (images rotated
then PIL-bilinear 224 px, no state, whole chunks open loop, StarVLA's gripper binarization, official
init state) are tests/sims/test_libero_protocol.py's, against LIBERO's raw renders.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.sims.test_libero_protocol import run_starvla_protocol_eval

pytest.importorskip("libero", reason="libero not installed (.[sims])")


def test_imported_starvla_policy_runs_starvlas_libero_protocol(
    starvla_policy_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = json.loads((starvla_policy_dir / "config.json").read_text())
    assert cfg["recipe"]["sim"] == {"name": "libero", "protocol": "starvla"}
    acts = run_starvla_protocol_eval(
        starvla_policy_dir, tmp_path / "eval", monkeypatch, int(cfg["head"]["horizon"]), episodes=1
    )
    assert set(np.unique(acts[:, 6]).tolist()) <= {-1.0, 1.0}
