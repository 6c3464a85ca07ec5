"""Parameter counts of a policy by part (``plug-vla show policy``), built on the meta device.

The architecture is rebuilt from the policy directory's config and assets under
``torch.device("meta")``: no weight is read or allocated, so an 8B policy is counted in seconds on a
laptop, and a directory holding only config.json (no weights) can be counted too. Backbones name
their parts through ``parameter_parts()`` (label -> parameter-name prefix); anything a backbone
does not name is reported as "backbone (other)"; the head is broken down by its top-level modules.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from plug_vla.compose.components import build_components


def part_counts(backbone: nn.Module, head: nn.Module) -> list[tuple[str, int]]:
    """[(label, parameters)] for the backbone's parts, then the head and its top-level modules.

    Tied weights count once (``named_parameters`` yields a shared tensor under its first name)."""
    rows: list[tuple[str, int]] = []
    named = list(backbone.named_parameters())
    parts = getattr(backbone, "parameter_parts", None)
    prefixes: Mapping[str, str] = parts() if callable(parts) else {}
    taken: set[str] = set()
    for label, prefix in prefixes.items():
        hit = [(n, p) for n, p in named if n.startswith(prefix) and n not in taken]
        taken.update(n for n, _ in hit)
        rows.append((f"backbone {label}", sum(p.numel() for _, p in hit)))
    rest = sum(p.numel() for n, p in named if n not in taken)
    if rest or not prefixes:
        rows.append(("backbone (other)" if prefixes else "backbone", rest))
    rows.append(("head", sum(p.numel() for p in head.parameters())))
    for name, child in head.named_children():
        n = sum(p.numel() for p in child.parameters())
        if n:
            rows.append((f"  head.{name}", n))
    direct = sum(p.numel() for p in head.parameters(recurse=False))
    if direct:
        rows.append(("  head (own parameters)", direct))
    return rows


def components_on_meta(
    nodes: Mapping[str, Any], stats: Mapping[str, Any] | None = None, assets: Path | None = None
) -> tuple[Any, Any, Any]:
    """(backbone, head, embodiment) of recipe nodes, every tensor on the meta device."""
    with torch.device("meta"):
        return build_components(
            nodes["backbone"], nodes["head"], nodes["embodiment"], stats=stats, assets=assets
        )


def policy_part_counts(path: str | Path) -> list[tuple[str, int]]:
    """Part counts of the policy directory ``path`` (config.json; stats.json and assets/ if present)."""
    path = Path(path)
    cfg_path = path / "config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{path} is not a policy directory (no config.json)")
    cfg = json.loads(cfg_path.read_text())
    stats_path = path / "stats.json"
    stats = json.loads(stats_path.read_text()) if stats_path.is_file() else None
    assets = path / "assets"
    has_assets = (assets / "backbone").is_dir() and any((assets / "backbone").iterdir())
    backbone, head, _ = components_on_meta(cfg, stats, assets if has_assets else None)
    return part_counts(backbone, head)


def format_counts(rows: list[tuple[str, int]]) -> str:
    total = sum(n for label, n in rows if not label.startswith("  "))
    width = max(len(label) for label, _ in rows)
    lines = [f"{label:<{width}}  {n:>15,}" for label, n in rows]
    lines.append(f"{'total':<{width}}  {total:>15,}")
    return "\n".join(lines)
