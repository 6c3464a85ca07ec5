"""Registry failure modes with real entry points in real installed distributions."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from plug_vla.core.registry import HEADS, Registry, UnknownComponentError
from tests.conftest import run_cli, run_py


def test_import_loads_no_component() -> None:
    r = run_py("import sys, plug_vla; print(sorted(m for m in sys.modules if m.startswith('plug_vla.')))")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_lookup_loads_only_the_entry_asked_for(site_broken: Path, tmp_path: Path) -> None:
    log = tmp_path / "imports.log"
    code = textwrap.dedent(
        """
        import sys
        from plug_vla.core.registry import HEADS
        HEADS.get("oft")
        loaded = sorted(m for m in sys.modules if m.startswith(("plug_vla.heads.", "good_extra", "broken_plugin")))
        print(loaded)
        """
    )
    r = run_py(code, site=site_broken, env={"GOOD_EXTRA_IMPORT_LOG": str(log)})
    assert r.returncode == 0, r.stderr
    loaded = eval(r.stdout.strip())
    assert "plug_vla.heads.oft" in loaded
    assert not any(m.startswith(("good_extra", "broken_plugin")) for m in loaded)
    assert not log.exists(), "an unrelated plugin was imported by a lookup"


def test_unknown_name_lists_names_and_did_you_mean() -> None:
    with pytest.raises(UnknownComponentError) as e:
        HEADS.get("ofy")
    msg = str(e.value)
    assert "Did you mean 'oft'" in msg
    assert "oft" in msg.split("Available heads:")[1]


def test_unknown_kind() -> None:
    from plug_vla.core.registry import registry

    with pytest.raises(UnknownComponentError, match="Did you mean 'heads'"):
        registry("hedas")


def test_duplicate_name_names_both_distributions(site_dup: Path) -> None:
    r = run_py("from plug_vla.core.registry import HEADS\nHEADS.get('oft')", site=site_dup)
    assert r.returncode != 0
    assert "more than one distribution" in r.stderr
    assert "plug-vla 0.1.0" in r.stderr and "plug-vla-test-dup-oft 0.0.1" in r.stderr
    # other names keep working
    r = run_py(
        "from plug_vla.core.registry import HEADS\nprint(HEADS.get('pooled_mlp').__name__)", site=site_dup
    )
    assert r.returncode == 0, r.stderr
    assert "PooledMLPHead" in r.stdout


def test_broken_plugin_is_reported_and_isolated(site_broken: Path) -> None:
    r = run_cli("list", "heads", site=site_broken)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if "broken_head" in ln)
    assert "plug-vla-test-broken" in line and "BROKEN" in line and "not_installed_anywhere" in line
    assert "good_head" in r.stdout and "oft" in r.stdout
    r = run_py(
        "from plug_vla.core.registry import HEADS, PluginLoadError\n"
        "print(HEADS.get('oft').__name__)\n"
        "try:\n    HEADS.get('broken_head')\nexcept PluginLoadError as e:\n    print('ERR', e)\n",
        site=site_broken,
    )
    assert r.returncode == 0, r.stderr
    assert "OFTHead" in r.stdout
    assert "ERR heads 'broken_head' from plug-vla-test-broken failed to load: ImportError" in r.stdout


def test_strict_mode_fails_on_broken_plugin(site_broken: Path) -> None:
    r = run_cli("list", "heads", site=site_broken, env={"PLUG_VLA_STRICT_PLUGINS": "1"})
    assert r.returncode == 2
    assert "broken_head" in r.stderr and "plug-vla-test-broken" in r.stderr
    r = run_cli("--strict-plugins", "list", "heads", site=site_broken)
    assert r.returncode == 2
    r = run_py(
        "from plug_vla.core.registry import HEADS\nHEADS.get('oft')",
        site=site_broken,
        env={"PLUG_VLA_STRICT_PLUGINS": "1"},
    )
    assert r.returncode != 0 and "strict plugin mode" in r.stderr


def test_example_plugin_listed_with_distribution(site_example: Path) -> None:
    r = run_cli("list", "heads", site=site_example)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if ln.strip().startswith("pooled_mlp"))
    assert "plug-vla-example 0.1.0" in line
    r = run_cli("recipes", site=site_example)
    assert "example/pick_pooled" in r.stdout and "plug-vla-example" in r.stdout


def test_builtins_come_from_our_own_distribution() -> None:
    e = HEADS.entry("oft")
    assert e.dist == "plug-vla" and e.value == "plug_vla.heads.oft:OFTHead"


def test_programmatic_register_and_duplicate() -> None:
    reg: Registry[object] = Registry("widgets", group="plug_vla.test_widgets_none")
    reg.register("a", object)
    assert reg.get("a") is object
    with pytest.raises(LookupError, match="already registered"):
        reg.register("a", int)
