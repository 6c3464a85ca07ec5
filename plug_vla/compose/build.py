"""A recipe -> one ``VLAPolicy``: its components built by name (``components.py``), its optimizer
bound, and what the policy directory records (``PolicyMeta``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from plug_vla.compose.components import build_components, plain
from plug_vla.compose.policy import OptimConfig, PolicyMeta, VLAPolicy
from plug_vla.core.config import bind


def build_policy(
    cfg: Mapping[str, Any], stats: Mapping[str, Any] | None = None, assets: Path | None = None
) -> VLAPolicy:
    """A resolved recipe (backbone/head/embodiment/optim nodes) -> VLAPolicy. ``assets``: a policy
    directory's ``assets/`` (tokenizers, a fitted FAST vocabulary) when a fine-tune starts from it."""
    cfg = plain(cfg)
    backbone, head, embodiment = build_components(
        cfg["backbone"], cfg["head"], cfg["embodiment"], stats=stats, assets=assets
    )
    optim = bind(OptimConfig, cfg.get("optim") or {}, where="optim")
    meta = PolicyMeta(
        backbone=backbone.selected.as_dict(),
        head=head.selected.as_dict(),
        embodiment=embodiment.selected.as_dict(),
        recipe=cfg,
    )
    return VLAPolicy(backbone, head, embodiment, optim, meta)
