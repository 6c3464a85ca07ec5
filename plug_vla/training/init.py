"""``init:``: start a training run from a saved policy directory (an import or an earlier run).

A fine-tune keeps the network it starts from, so the recipe must build the directory's components
(same names; the weights load strictly, shape for shape). By default it also keeps the directory's
normalization statistics, as G0Tiny's ``use_pretrained_norm_stats: True`` does: the weights were
trained on that normalization, and a small new dataset's quantiles would shift every input.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from plug_vla.core.config import ConfigError

KINDS = ("embodiment", "backbone", "head")


@dataclass
class InitConfig:
    """Where the run's weights (and, by default, statistics) come from; default: a fresh network."""

    policy: str | None = None  # a policy directory (``plug-vla import ...`` or a run's ``policy/``)
    # policy: the directory's stats.json (G0Tiny's use_pretrained_norm_stats); data: the new data's
    norm_stats: Literal["policy", "data"] = "policy"


@dataclass(frozen=True)
class InitSource:
    """A verified policy directory and what the recipe's components differ in from it."""

    path: Path
    stats: dict[str, Any]
    differences: tuple[str, ...]  # "kind.field: recipe X, policy Y" (the weight load decides if fatal)


def _differences(kind: str, recipe: Any, saved: Any) -> list[str]:
    a, b = dataclasses.asdict(recipe), dataclasses.asdict(saved)
    return [
        f"{kind}.{k}: recipe {a.get(k)!r}, policy {b.get(k)!r}"
        for k in sorted(set(a) | set(b))
        if json.dumps(a.get(k), sort_keys=True, default=str)
        != json.dumps(b.get(k), sort_keys=True, default=str)
    ]


def read_init(init: InitConfig, selected: dict[str, Any]) -> InitSource | None:
    """Verify ``init.policy`` (manifest, component names) against the recipe's selected components.

    ``selected``: kind -> the recipe's ``Selected`` (``plug_vla.compose.components.select``)."""
    if init.policy is None:
        return None
    from plug_vla.compose.components import select
    from plug_vla.core.io import verify_manifest
    from plug_vla.core.registry import REGISTRIES

    path = Path(init.policy)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(
            f"init.policy: {path} is not a policy directory (no config.json); give the output of "
            "`plug-vla import starvla|galaxea` or a run's policy/ directory"
        )
    verify_manifest(path)  # as VLAPolicy.from_dir: no byte is trusted before the manifest agrees
    saved = json.loads((path / "config.json").read_text())
    diffs: list[str] = []
    for kind in KINDS:
        name = (saved.get(kind) or {}).get("name")
        if selected[kind].name != name:
            raise ConfigError(
                f"init.policy: {kind} is {selected[kind].name!r} in the recipe but {name!r} in "
                f"{path / 'config.json'}; a fine-tune keeps the directory's network: set {kind}={name} "
                "(or a recipe built on it)"
            )
        theirs = select(kind, REGISTRIES[kind + "s"], saved[kind]).config
        diffs += _differences(kind, selected[kind].config, theirs)
    stats = json.loads((path / "stats.json").read_text())
    return InitSource(path, stats, tuple(diffs))


def describe(src: InitSource, init: InitConfig) -> list[str]:
    """Lines for ``plug-vla validate``."""
    lines = [
        f"init        {src.path}: manifest ok, components match by name; stats from the "
        + ("policy directory" if init.norm_stats == "policy" else "data")
    ]
    lines += [f"init        differs (the strict weight load decides): {d}" for d in src.differences]
    return lines
