"""Plugins that end the process at import (``sys.exit()``, any BaseException but Ctrl-C) are isolated
like plugins that raise; ``plug-vla list`` marks broken and duplicate entries; ``--strict-plugins``
makes every command fail on them.

The site holds installed distributions as pip lays them out (``<name>.dist-info`` with METADATA and
entry_points.txt beside the package), read by importlib.metadata exactly as pip-installed ones.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from plug_vla.core.registry import PluginLoadError, Registry
from tests.conftest import run_cli, run_py

DISTS = {
    # dist name: (module, module source, entry points of plug_vla.heads)
    "plug-vla-test-exit": (
        "exit_plugin",
        "import sys\nsys.exit('exit_plugin refuses to load')\n",
        "exit_head",
    ),
    "plug-vla-test-base": ("base_plugin", "raise GeneratorExit('odd but possible')\n", "base_head"),
    "plug-vla-test-ctrlc": ("ctrlc_plugin", "raise KeyboardInterrupt\n", "ctrlc_head"),
    "plug-vla-test-twin": ("twin_plugin", "from plug_vla.heads.fast import FastHead as Head\n", "fast"),
}


def make_site(root: Path, dists: dict[str, tuple[str, str, str]]) -> Path:
    for dist, (mod, src, head) in dists.items():
        (root / mod).mkdir(parents=True)
        (root / mod / "__init__.py").write_text(src)
        info = root / f"{dist.replace('-', '_')}-0.0.1.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.0.1\n")
        (info / "entry_points.txt").write_text(f"[plug_vla.heads]\n{head} = {mod}:Head\n")
    return root


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_site(
        tmp_path_factory.mktemp("site_exit"), {k: v for k, v in DISTS.items() if "ctrlc" not in k}
    )


def test_exit_and_base_exceptions_at_import_are_isolated(site: Path) -> None:
    code = textwrap.dedent(
        """
        from plug_vla.core.registry import HEADS, PluginLoadError
        for name in ("exit_head", "base_head"):
            try:
                HEADS.get(name)
            except PluginLoadError as e:
                print("ERR", e)
        print("OK", HEADS.get("oft").__name__)
        print("BROKEN", sorted(b.name for b in HEADS.broken()))
        """
    )
    r = run_py(code, site=site)
    assert r.returncode == 0, r.stderr
    assert (
        "ERR heads 'exit_head' from plug-vla-test-exit failed to load: SystemExit: exit_plugin refuses"
        in r.stdout
    )
    assert "ERR heads 'base_head' from plug-vla-test-base failed to load: GeneratorExit" in r.stdout
    assert "OK OFTHead" in r.stdout and "BROKEN ['base_head', 'exit_head']" in r.stdout


def test_in_process_exit_is_recorded_and_ctrl_c_still_interrupts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    site = make_site(tmp_path, {k: v for k, v in DISTS.items() if "exit" in k or "ctrlc" in k})
    monkeypatch.syspath_prepend(str(site))
    reg: Registry[object] = Registry("heads")
    with pytest.raises(PluginLoadError, match="SystemExit: exit_plugin refuses to load"):
        reg.get("exit_head")
    with pytest.raises(KeyboardInterrupt):
        reg.get("ctrlc_head")
    assert reg.get("oft").__name__ == "OFTHead"  # the other entries still load


def test_list_marks_broken_and_duplicate_entries_and_strict_fails_every_command(site: Path) -> None:
    r = run_cli("list", "heads", site=site)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    exit_line = next(ln for ln in lines if ln.strip().startswith("exit_head"))
    assert "plug-vla-test-exit" in exit_line and "BROKEN: SystemExit" in exit_line
    fast = [ln for ln in lines if ln.strip().startswith("fast ")]
    assert len(fast) == 2 and all("DUPLICATE" in ln for ln in fast), fast
    assert "also registered by plug-vla-test-twin" in next(ln for ln in fast if " plug-vla 0" in ln)
    assert "2 broken plugin(s), 1 duplicate name(s)" in r.stderr
    r = run_cli("--strict-plugins", "recipes", site=site)  # a command that never looks up a head
    assert r.returncode == 2 and "strict plugin mode" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert "exit_head" in r.stderr or "base_head" in r.stderr
