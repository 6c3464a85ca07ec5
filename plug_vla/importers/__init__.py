"""Converters from other frameworks' saved policies into plug_vla policy directories."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from plug_vla.core.config import ConfigError


def move_prefix(key: str, moves: Mapping[str, str] | Any) -> str | None:
    """``key`` with its first matching source prefix replaced (``moves``: (src, dst) pairs or a
    mapping), or None when no prefix matches: the caller lists such keys as having no place."""
    for a, b in moves.items() if isinstance(moves, Mapping) else moves:
        if key.startswith(a):
            return b + key[len(a) :]
    return None


def load_exact(policy: Any, weights: Mapping[str, Any], where: str, built: str) -> Any:
    """Load mapped ``weights`` into ``policy`` strictly, or stop naming the first keys that differ.

    Every importer ends here: a checkpoint that does not fit the network built from its config is an
    error listing the first missing / unexpected keys and differing shapes, never a partial load.
    ``where`` names the checkpoint file, ``built`` what the network was built from."""
    own = policy.state_dict()
    missing = sorted(set(own) - set(weights))
    unexpected = sorted(set(weights) - set(own))
    if missing or unexpected:
        raise ConfigError(
            f"{where}: the state dict does not match the network built from {built}: "
            f"missing {missing[:5]}, unexpected {unexpected[:5]}"
        )
    bad = [k for k, v in weights.items() if tuple(v.shape) != tuple(own[k].shape)]
    if bad:
        raise ConfigError(
            f"{where}: shapes differ from the network built from {built}: "
            + ", ".join(f"{k} {tuple(weights[k].shape)} vs {tuple(own[k].shape)}" for k in bad[:4])
        )
    policy.load_state_dict({k: v.to(own[k].dtype) for k, v in weights.items()}, strict=True)
    return policy
