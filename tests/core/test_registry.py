"""A policy directory records the distribution of each component; loading one whose plugin is not
installed names the distribution and version to install."""

from __future__ import annotations

import json
from importlib import metadata
from pathlib import Path

import pytest

from tests.conftest import run_py

WRITE = """
import json, sys
from pathlib import Path
from plug_vla.compose.build import build_policy
src, out = Path(sys.argv[1]), Path(sys.argv[2])
cfg = json.loads((src / "config.json").read_text())["recipe"]
cfg["head"] = {"name": "pooled_mlp", "horizon": cfg["head"]["horizon"]}
build_policy(cfg, stats=json.loads((src / "stats.json").read_text())).save_policy_dir(out)
"""


def test_missing_plugin_names_the_distribution_to_install(
    tiny_policy_dir: Path, site_example: Path, tmp_path: Path
) -> None:
    from plug_vla.compose.policy import VLAPolicy
    from plug_vla.core.registry import MissingPluginError

    out = tmp_path / "policy"
    code = f"import sys; sys.argv = ['-', {str(tiny_policy_dir)!r}, {str(out)!r}]\n" + WRITE
    r = run_py(code, site=site_example)  # written where the example plugin is installed
    assert r.returncode == 0, r.stderr[-3000:]
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["head"]["provided_by"] == {"dist": "plug-vla-example", "version": "0.1.0"}
    assert cfg["backbone"]["provided_by"] == {"dist": "plug-vla", "version": metadata.version("plug-vla")}
    with pytest.raises(MissingPluginError) as e:  # loaded here, where it is not installed
        VLAPolicy.from_dir(out)
    msg = str(e.value)
    assert "head 'pooled_mlp' is not registered" in msg and "plug-vla-example is not installed" in msg
    assert "install plug-vla-example==0.1.0" in msg
