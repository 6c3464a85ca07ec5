"""``plug-vla validate``: a whole recipe checked without building weights.

Every component resolved and its arguments bound, the optimizer and the trainer / data / eval / run
sections bound, the distributed strategy object built, and every input on disk listed if missing.
It sits in training because the sections it binds are the training run's.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from plug_vla.compose.components import plain, select
from plug_vla.compose.policy import OptimConfig
from plug_vla.core.config import bind
from plug_vla.core.registry import BACKBONES, EMBODIMENTS, HEADS, SIMS
from plug_vla.training.init import describe as describe_init
from plug_vla.training.init import read_init
from plug_vla.training.strategies import make_strategy, strategy_kwargs
from plug_vla.training.train import SECTIONS, missing_inputs


def validate_recipe(cfg: Mapping[str, Any]) -> list[str]:
    """Resolve every component and bind every argument without building weights."""
    cfg = plain(cfg)
    lines = []
    selected = {}
    for kind, reg in (("embodiment", EMBODIMENTS), ("backbone", BACKBONES), ("head", HEADS)):
        sel = selected[kind] = select(kind, reg, cfg.get(kind))
        entry = reg.entry(sel.name)
        lines.append(
            f"{kind:<11} {sel.name:<18} {entry.dist} {entry.version}  {type(sel.config).__name__} ok"
        )
    bind(OptimConfig, cfg.get("optim") or {}, where="optim")
    lines.append("optim       bound ok")
    bound = {key: bind(cls, cfg.get(key) or {}, where=key) for key, cls in SECTIONS.items()}
    lines.append(f"{'/'.join(SECTIONS)}  bound ok")
    source = read_init(bound["init"], selected)  # the same checks as train's, weights aside
    if source is not None:
        lines += describe_init(source, bound["init"])
    strategy = bound["trainer"].strategy
    if isinstance(strategy, Mapping):
        name, kw = strategy_kwargs(strategy)
        built = make_strategy(strategy)  # the Lightning strategy object itself (no process group yet)
        lines.append(
            f"strategy    {name:<18} {type(built).__name__} ({', '.join(sorted(kw)) or 'defaults'}) ok"
        )
    if cfg.get("sim"):
        sim = select("sim", SIMS, cfg["sim"])
        lines.append(f"sim         {sim.name:<18} {type(sim.config).__name__} ok")
    missing = missing_inputs(cfg, bound["data"])
    for m in missing:
        lines.append(f"missing     {m}")
    if not missing:
        lines.append("inputs      every dataset and pretrained folder is on disk")
    return lines
