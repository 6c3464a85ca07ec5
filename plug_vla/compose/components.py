"""Components from their names: registry lookup, typed config binding, shape checks.

The policy (``policy.py``) rebuilds itself from its directory with these, and ``build.py`` builds
one from a recipe with them. Everything here runs before any weight is trained, so a typo or a
mismatch fails fast with one message naming the key.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from plug_vla.core.config import ConfigError, bind, to_dict
from plug_vla.core.contracts import ContractError, Schema
from plug_vla.core.registry import BACKBONES, EMBODIMENTS, HEADS, Registry
from plug_vla.heads.base import HeadSpec


@dataclass(frozen=True)
class Selected:
    """A component picked by name with its bound (typed) config."""

    kind: str
    name: str
    cls: type
    config: Any
    origin: dict[str, str] | None = None  # the distribution (and version) that registered it

    def as_dict(self) -> dict[str, Any]:
        """What a policy directory records: name, provider (``provided_by``), config."""
        head = {"name": self.name} | ({PROVIDED_BY: dict(self.origin)} if self.origin else {})
        return head | to_dict(self.config)


# the key of a saved component node naming its distribution: loading without it installed says
# what to install (plug_vla.core.registry.MissingPluginError)
PROVIDED_BY = "provided_by"


def plain(node: Mapping[str, Any] | Any) -> dict[str, Any]:
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(node, DictConfig):
            return dict(OmegaConf.to_container(node, resolve=True))  # type: ignore[arg-type]
    except ImportError:  # pragma: no cover
        pass
    return dict(node)


def select(kind: str, registry: Registry[Any], node: Mapping[str, Any] | None) -> Selected:
    """``{name: oft, horizon: 8}`` -> Selected(cls=OFTHead, config=OFTHead.Config(horizon=8))."""
    if node is None:
        raise ConfigError(f"{kind}: missing (choose one with {kind}=<name>; see `plug-vla list {kind}s`)")
    d = plain(node)
    d.pop("fetch", None)  # where ``pretrained`` comes from: read by the training preflight, not the component
    recorded = d.pop(PROVIDED_BY, None)  # a saved policy's record of the providing distribution
    name = d.pop("name", None)
    if not name:
        raise ConfigError(f"{kind}.name: required (one of: {', '.join(registry.names())})")
    cls = registry.get(str(name), origin=recorded if isinstance(recorded, Mapping) else None)
    cfg_cls = getattr(cls, "Config", None)
    if cfg_cls is None:
        raise ConfigError(f"{kind} {name!r}: component class {cls.__name__} declares no Config dataclass")
    origin = registry.entry(str(name)).origin()
    return Selected(kind, str(name), cls, bind(cfg_cls, d, where=kind), origin)


def check_signature(sel: Selected, *args_names: str) -> None:
    """The component constructor must accept (config, <args_names>...): catches plugin API drift early."""
    params = list(inspect.signature(sel.cls.__init__).parameters)[1:]
    need = ["config", *args_names]
    if params[: len(need)] != need and len(params) < len(need):
        raise ConfigError(f"{sel.kind} {sel.name!r}: constructor takes {params}, plug_vla passes {need}")


def head_spec(backbone: Any, schema: Schema, num_embodiments: int = 1) -> HeadSpec:
    return HeadSpec(
        feature_dim=int(backbone.feature_dim),
        action_dim=schema.action_dim,
        state_dim=schema.state_dim,
        num_embodiments=num_embodiments,
        backbone_has_lm=bool(getattr(backbone, "has_language_model", False)),
        backbone_layers=int(backbone.num_layers_exposed()) if hasattr(backbone, "num_layers_exposed") else 0,
        backbone_kv_dim=int(getattr(backbone, "kv_dim", 0) or 0),
    )


def check_shapes(schema: Schema, backbone: Any, head: Any) -> None:
    """Static checks from declarations, before any data flows."""
    if head.action_dim != schema.action_dim:
        raise ContractError(f"head action_dim {head.action_dim} != embodiment action_dim {schema.action_dim}")
    if getattr(head, "horizon", 0) <= 0:
        raise ContractError(f"head horizon must be positive, got {getattr(head, 'horizon', None)}")
    bb_schema = getattr(backbone, "schema", None)
    if bb_schema is not None and bb_schema.camera_names != schema.camera_names:
        raise ContractError(
            f"backbone cameras {bb_schema.camera_names} != embodiment cameras {schema.camera_names}"
        )
    if head.wants_layer_kv and not getattr(backbone, "supports_layer_kv", False):
        raise ContractError(
            f"head {type(head).__name__} attends to per-layer prefix K/V, which backbone "
            f"{type(backbone).__name__} does not expose"
        )


def build_components(
    backbone_node: Mapping[str, Any],
    head_node: Mapping[str, Any],
    embodiment_node: Mapping[str, Any],
    stats: Mapping[str, Any] | None = None,
    assets: Path | None = None,
) -> tuple[Any, Any, Any]:
    emb_sel = select("embodiment", EMBODIMENTS, embodiment_node)
    bb_sel = select("backbone", BACKBONES, backbone_node)
    head_sel = select("head", HEADS, head_node)
    embodiment = emb_sel.cls(emb_sel.config, stats)
    schema = embodiment.schema
    backbone = bb_sel.cls(bb_sel.config, schema, assets=None if assets is None else assets / "backbone")
    spec = head_spec(
        backbone, schema, num_embodiments=int(getattr(head_sel.config, "num_embodiments", 1) or 1)
    )
    head = head_sel.cls(head_sel.config, spec, assets=None if assets is None else assets / "head")
    check_shapes(schema, backbone, head)
    for obj, sel in ((backbone, bb_sel), (head, head_sel), (embodiment, emb_sel)):
        obj.selected = sel  # name + typed config: what the policy directory records
    return backbone, head, embodiment
