"""The layers stay the way docs/ARCHITECTURE.md draws them: ``lint-imports`` (import-linter) checks
pyproject's contracts over every import of the package, function-level ones included, so a wrong-way
import fails CI where it is written. The second test proves the check can fail: it copies the package,
adds one wrong-way import and expects the broken contract to be named."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).parent / "lint-imports"


def _lint(cwd: Path, pythonpath: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(pythonpath)}
    return subprocess.run(
        [str(LINT), "--no-cache", "--config", str(cwd / "pyproject.toml")],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_layer_contracts_are_kept() -> None:
    r = _lint(REPO, REPO)
    assert r.returncode == 0, (
        f"a layer contract is broken (pyproject [tool.importlinter]):\n{r.stdout[-4000:]}"
    )
    assert "0 broken" in r.stdout


def test_a_wrong_way_import_breaks_the_check(tmp_path: Path) -> None:
    shutil.copytree(REPO / "plug_vla", tmp_path / "plug_vla", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    contracts = tmp_path / "plug_vla" / "core" / "contracts.py"
    contracts.write_text(
        contracts.read_text() + "\n\ndef _up():\n    from plug_vla.compose import policy  # noqa\n"
    )
    head = tmp_path / "plug_vla" / "heads" / "base.py"
    head.write_text(
        head.read_text() + "\n\ndef _peek():\n    from plug_vla.embodiments import base  # noqa\n"
    )
    r = _lint(tmp_path, tmp_path)
    assert r.returncode != 0, r.stdout[-3000:]
    assert "plug_vla.core.contracts -> plug_vla.compose.policy" in r.stdout, r.stdout[-3000:]
    assert "plug_vla.heads.base -> plug_vla.embodiments.base" in r.stdout, r.stdout[-3000:]
