"""Every registered component says what it is: its class docstring's first line is the one-line
description ``plug-vla list`` prints, checked over every entry of every registry (plugins' too).
And one naming rule for config classes: ``<Component>Config`` (``OFTHead`` -> ``OFTHeadConfig``)."""

from __future__ import annotations

import contextlib
import io

import pytest

from plug_vla.cli import main
from plug_vla.core.registry import KINDS, REGISTRIES

ENTRIES = [(kind, name) for kind in KINDS if kind != "recipes" for name in REGISTRIES[kind].names()]


@pytest.fixture(scope="module")
def listing() -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["list"]) == 0
    return out.getvalue()


@pytest.mark.parametrize(("kind", "name"), ENTRIES, ids=[f"{k}:{n}" for k, n in ENTRIES])
def test_component_has_a_one_line_description_that_list_shows(kind: str, name: str, listing: str) -> None:
    cls = REGISTRIES[kind].get(name)
    own = vars(cls).get("__doc__")  # a docstring of its own, not one a base class lends
    assert own and own.strip(), f"{kind} {name!r}: {cls.__module__}.{cls.__qualname__} has no class docstring"
    first = own.strip().splitlines()[0]
    line = next(ln for ln in listing.splitlines() if ln.strip().startswith(f"{name} "))
    assert first[:40] in line, f"`plug-vla list` does not show {name!r}'s description:\n{line}"


@pytest.mark.parametrize(("kind", "name"), ENTRIES, ids=[f"{k}:{n}" for k, n in ENTRIES])
def test_config_class_is_named_after_its_component(kind: str, name: str) -> None:
    cls = REGISTRIES[kind].get(name)
    assert cls.Config.__name__ == f"{cls.__name__}Config", (
        f"{kind} {name!r}: {cls.__name__}.Config is {cls.Config.__name__}; name it {cls.__name__}Config"
    )
