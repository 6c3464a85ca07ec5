"""``plug_vla.serve.safety.SafetyFilter`` applied to served action chunks: ``--safety CONFIG``.

CONFIG is a YAML / JSON mapping of :class:`plug_vla.serve.safety.SafetyConfig` fields (``dim`` defaults to the
policy's raw action dim), optionally nested under ``safety:``, plus two server-side keys:

- ``fk: panda``: forward kinematics for a workspace box on joint commands
  (``plug_vla.embodiments.kinematics.Kinematics.panda().fk``).
- ``executed_steps: K``: how many actions of each chunk the client executes before it asks again
  (its replan interval; default: the whole chunk). The filter limits every step against the one before
  it, as executed; the next chunk's first step is then limited against step K of this one, the last
  command the robot actually received, rather than against the chunk's never-executed tail.

One filter per connection (the velocity limit remembers that client's previous command). The first
chunk of a connection has no previous command, so its first step is limited by the command bounds only.
A command the filter rejects (non-finite, outside the workspace) is replaced by the held last safe
command, as the filter decides; when nothing safe can be held the request gets an ``unsafe_action``
error and no actions. Each reply carries ``safety``: intervention counts and the rejected step indices.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from plug_vla.serve.protocol import ProtocolError

SERVER_KEYS = ("fk", "executed_steps")


class ChunkSafety:
    """Adapts one stateful SafetyFilter to the server's ``filter(actions (H, D), raw_obs) -> actions``."""

    def __init__(self, safety_filter: Any, executed_steps: int | None = None) -> None:
        self.filter = safety_filter
        self.executed_steps = executed_steps
        self.last_report: dict[str, Any] | None = None

    def __call__(self, actions: np.ndarray, raw_obs: Mapping[str, np.ndarray]) -> np.ndarray:
        from plug_vla.serve.safety import SafetyError

        try:
            results = self.filter.filter_chunk(np.asarray(actions, dtype=np.float64))
        except SafetyError as e:
            raise ProtocolError("unsafe_action", f"{e}; nothing was sent") from None
        if any(r.action is None for r in results):
            raise ProtocolError("safety_stop", "the safety filter stopped the robot; nothing was sent")
        out = np.stack([np.asarray(r.action, dtype=np.float64) for r in results])
        k = min(max(int(self.executed_steps or len(results)), 1), len(results))
        self.filter.last = out[k - 1].copy()  # the reference for the next chunk: the last executed command
        counts: dict[str, int] = {}
        for r in results:
            for note in r.interventions:
                counts[note.kind] = counts.get(note.kind, 0) + 1
        self.last_report = {
            "interventions": counts,
            "rejected_steps": [i for i, r in enumerate(results) if not r.accepted],
        }
        return out.astype(np.float32)


def read_safety_spec(spec: str) -> dict[str, Any]:
    """``default`` or a YAML / JSON file -> the mapping of config fields (plus server keys)."""
    from plug_vla.core.config import ConfigError

    if spec == "default":
        return {}
    path = Path(spec)
    if not path.exists():
        raise ConfigError(f"--safety {spec!r}: no such file (a YAML/JSON SafetyConfig mapping, or 'default')")
    text = path.read_text()
    if path.suffix == ".json":
        data = json.loads(text)
    else:
        import yaml

        data = yaml.safe_load(text) or {}
    if isinstance(data, Mapping) and isinstance(data.get("safety"), Mapping):
        data = data["safety"]
    if not isinstance(data, Mapping):
        raise ConfigError(
            f"--safety {spec}: expected a mapping of SafetyConfig fields, got {type(data).__name__}"
        )
    return dict(data)


def safety_factory(node: Mapping[str, Any], action_dim: int) -> Callable[[], ChunkSafety]:
    """Bind the config now (a typo fails at startup) and return a factory of per-connection filters."""
    from plug_vla.core.config import ConfigError, bind
    from plug_vla.serve.safety import SafetyConfig, SafetyFilter

    node = dict(node)
    fk_name = node.pop("fk", None)
    executed = node.pop("executed_steps", None)
    node.setdefault("dim", action_dim)
    cfg = bind(SafetyConfig, node, where="safety")
    if cfg.dim != action_dim:
        raise ConfigError(f"safety.dim: {cfg.dim}, but the policy's actions have {action_dim} dims")
    fk = None
    if fk_name is not None:
        if fk_name != "panda":
            raise ConfigError(f"safety.fk: {fk_name!r} unknown (known: panda)")
        from plug_vla.embodiments.kinematics import Kinematics

        fk = Kinematics.panda().fk
    if executed is not None and (isinstance(executed, bool) or not isinstance(executed, int) or executed < 1):
        raise ConfigError(f"safety.executed_steps: {executed!r}, expected an int >= 1")
    try:
        SafetyFilter(cfg, fk=fk)  # config errors (lower > upper, box without fk) surface at startup
    except ValueError as e:
        raise ConfigError(str(e)) from None

    def factory() -> ChunkSafety:
        return ChunkSafety(SafetyFilter(cfg, fk=fk), executed)

    return factory


def load_safety(spec: str | None, policy: Any) -> Callable[[], ChunkSafety] | None:
    """``--safety`` value -> factory of per-connection filters, or None when no filter is configured."""
    if spec is None:
        return None
    return safety_factory(read_safety_spec(spec), int(policy.embodiment.raw_action_dim))
