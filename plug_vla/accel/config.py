"""The recipe's ``accel:`` section: which fast path ``serve``, ``eval``, ``predict`` and ``train`` take.

Why typed here: one definition read by every command, bound with the project's binder
(``plug_vla.core.config.bind``), so ``accel.mode=fast`` fails before any work with an error naming
``accel.mode`` and the allowed values. The section is saved with the recipe in the policy
directory's ``config.json`` (``recipe.accel``); a command's overrides replace single keys of it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from plug_vla.core.config import bind, parse_key_values

__all__ = ["AccelConfig", "accel_config", "parse_overrides"]

Mode = Literal["auto", "off", "compile", "graph"]
Kernels = Literal["auto", "triton", "torch"]
Backend = Literal["inductor", "aot_eager", "eager"]


@dataclass(frozen=True)
class AccelConfig:
    """``mode``: ``off`` = the eager reference; ``compile`` = ``torch.compile`` of the parts
    ``predict_action`` runs; ``graph`` = compile with CUDA-graph capture where a part's shapes are
    static (others compile); ``auto`` = on CUDA the fastest that applies, on the CPU ``off``.
    ``kernels``: ``triton`` = the Triton custom ops where a module selects them (``auto``: where
    available), ``torch`` = plain ops. ``backend``: ``torch.compile``'s backend; ``aot_eager`` /
    ``eager`` trace with dynamo but run eager kernels (tests, debugging a miscompile).
    ``skip``: part names left eager (``head.denoise_step``, or ``backbone.*``)."""

    mode: Mode = "auto"
    kernels: Kernels = "auto"
    backend: Backend = "inductor"
    skip: tuple[str, ...] = ()
    fullgraph: bool = False  # a graph break is an error instead of a silent split (debugging)

    def __post_init__(self) -> None:
        if self.mode == "graph" and self.backend != "inductor":
            raise ValueError(
                f"accel.mode=graph captures CUDA graphs through inductor; accel.backend={self.backend} "
                "has none (use accel.mode=compile, or accel.backend=inductor)"
            )


def parse_overrides(items: Sequence[str], flag: str = "--accel") -> dict[str, Any]:
    """``["mode=off", "accel.kernels=torch"]`` -> ``{"mode": "off", "kernels": "torch"}``."""
    return parse_key_values(items, flag, "accel", "mode=off")


def accel_config(
    recipe: Mapping[str, Any] | None = None, overrides: Mapping[str, Any] | None = None
) -> AccelConfig:
    """The recipe's ``accel`` section with ``overrides`` on top, bound (errors name ``accel.<key>``)."""
    values = {**dict((recipe or {}).get("accel") or {}), **dict(overrides or {})}
    if values.get("mode") is False:  # YAML 1.1 (PyYAML, `key=value` overrides) reads `off` as false
        values["mode"] = "off"
    return bind(AccelConfig, values, where="accel")


def train_note(cfg: AccelConfig) -> str | None:
    """What ``plug-vla train`` says about the section: it binds and validates it, but its step runs
    eager (the graphed training step of issue 22 is not wired into train yet)."""
    if cfg.mode in ("compile", "graph"):
        return (
            f"accel.mode={cfg.mode}: plug-vla train runs the eager training step; the compiled / graphed "
            "training step is not wired into train yet (issue 22). serve, eval and predict apply it"
        )
    return None
