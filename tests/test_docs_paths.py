"""The docs name only files that exist: every repository path written in README.md and docs/*.md
(``plug_vla/...``, ``tests/...``, ``bench/...``, ...) is checked against the tree, so a move or a
rename that forgets the docs fails here rather than in a reader's shell."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = sorted([REPO / "README.md", *(REPO / "docs").glob("*.md")])
ROOTS = ("plug_vla", "tests", "bench", "docs", "scripts", "plugins", ".ci")
# a path starts at a word boundary with one of the roots; placeholders (<name>), globs and pytest
# node ids are cut where they start
PATH = re.compile(r"(?<![\w./-])((?:" + "|".join(re.escape(r) for r in ROOTS) + r")/[\w./-]*)")


def paths_in(text: str) -> set[str]:
    out = set()
    for m in PATH.finditer(text):
        p = m.group(1).rstrip(".,:;)-")
        end = m.end(1)
        if end < len(text) and text[end] in "<*{":  # plug_vla/recipes/head/<name>.yaml: a pattern
            continue
        out.add(p)
    return out


def test_the_scanner_finds_paths() -> None:
    found = paths_in("see `plug_vla/core/contracts.py`, tests/test_cli.py::test_x and tests/heads/<name>.py.")
    assert found == {"plug_vla/core/contracts.py", "tests/test_cli.py"}


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(REPO).as_posix())
def test_every_path_a_doc_names_exists(doc: Path) -> None:
    missing = sorted(p for p in paths_in(doc.read_text()) if not (REPO / p).exists())
    assert not missing, f"{doc.relative_to(REPO)} names paths that do not exist: {missing}"
