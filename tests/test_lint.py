"""The code base stays ruff-clean and ruff-formatted (pyproject's [tool.ruff]): CI fails on either,
so style drift is caught where it is introduced, not in a later sweep."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("args", [["check"], ["format", "--check"]], ids=["lint", "format"])
def test_ruff(args: list[str]) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "ruff", *args, "."], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, (
        f"ruff {' '.join(args)} failed (fix: .venv/bin/ruff {' '.join(a for a in args if a != '--check')} .)\n"
        + proc.stdout[-4000:]
        + proc.stderr[-2000:]
    )
