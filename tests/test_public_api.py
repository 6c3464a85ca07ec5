"""The public API: every name in ``plug_vla.__all__`` resolves to the object its defining module
holds, and ``import plug_vla`` stays cheap (no torch) because the names load on first use."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

import plug_vla


@pytest.mark.parametrize("name", plug_vla.__all__)
def test_public_name_resolves_to_its_definition(name: str) -> None:
    module = importlib.import_module(plug_vla._API[name])
    obj = getattr(plug_vla, name)
    assert obj is getattr(module, name)
    if hasattr(obj, "__module__") and isinstance(
        obj, type | type(test_public_name_resolves_to_its_definition)
    ):
        assert obj.__module__ == module.__name__, (
            f"{name} is re-exported by {module.__name__}, not defined there"
        )


def test_unknown_name_is_an_attribute_error_naming_the_public_list() -> None:
    with pytest.raises(AttributeError, match="plug_vla.__all__"):
        _ = plug_vla.VLApolicy  # noqa: B018


def test_import_plug_vla_loads_no_torch() -> None:
    code = "import sys, plug_vla; print('torch' in sys.modules, 'plug_vla.core.contracts' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["False", "False"], out.stdout + out.stderr
