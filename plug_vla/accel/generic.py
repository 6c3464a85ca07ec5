"""The generic fast path: any backbone x head pair, compiled in place on the policy's own modules.

Why in place: the fast path must be the modules themselves (issue 22), so a model change is made
once. Each component declares the methods ``predict_action`` runs (``accel_parts``, see
``plug_vla.core.accel_parts``); ``apply_accel`` replaces each with ``torch.compile`` of that same bound
method (an instance attribute shadowing the class's; the weights are the module's own, nothing is
copied), with CUDA-graph capture (inductor's ``reduce-overhead``) for parts whose shapes are
static. ``remove_accel`` (and ``mode: off``) deletes those attributes: the eager reference again.

The report says part by part what was applied and, for every part that fell back, why. Falling
back never changes a result: a fallback is the eager method, or compile instead of graph.
"""

from __future__ import annotations

import fnmatch
import functools
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from torch import Tensor, nn

from plug_vla.accel.config import AccelConfig
from plug_vla.core.accel_parts import AccelPart
from plug_vla.core.config import ConfigError

__all__ = ["AccelReport", "PartResult", "apply_accel", "policy_parts", "remove_accel"]

log = logging.getLogger(__name__)

MARK = "plug_vla_accel"  # set on every wrapper apply_accel installs (what remove_accel deletes)
Applied = Literal["graph", "compile", "eager"]


@dataclass(frozen=True)
class PartResult:
    name: str  # "backbone.vision", "head.denoise_step"
    target: str  # "FlowHead.velocity": the method that was (or was not) compiled
    applied: Applied
    why: str = ""


@dataclass
class AccelReport:
    """What ``apply_accel`` did: the mode asked for and taken, the kernels, and every part."""

    mode: str
    resolved: str
    device: str
    backend: str
    kernels: str
    parts: list[PartResult] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def applied(self, name: str) -> Applied:
        """What part ``name`` got (KeyError for a part the policy does not declare)."""
        for p in self.parts:
            if p.name == name:
                return p.applied
        raise KeyError(f"no accel part {name!r}; parts: {[p.name for p in self.parts]}")

    def lines(self) -> list[str]:
        head = f"mode={self.mode} -> {self.resolved} on {self.device}"
        if self.resolved != "off":
            head += f" (backend {self.backend})"
        out = [head, f"kernels: {self.kernels}"]
        for p in self.parts:
            out.append(f"  {p.name} [{p.target}]: {p.applied}" + (f" ({p.why})" if p.why else ""))
        return out + self.notes

    def __str__(self) -> str:
        return "\n".join(self.lines())


def policy_parts(policy: Any) -> dict[str, AccelPart]:
    """Every part the policy's backbone and head declare, named ``backbone.<x>`` / ``head.<x>``."""
    out: dict[str, AccelPart] = {}
    for prefix in ("backbone", "head"):
        component = getattr(policy, prefix)
        for name, part in component.accel_parts().items():
            out[f"{prefix}.{name}"] = part
    return out


def _wrappers(policy: nn.Module) -> Iterator[tuple[nn.Module, str]]:
    for module in policy.modules():
        for attr, value in list(vars(module).items()):
            if callable(value) and hasattr(value, MARK):
                yield module, attr


def remove_accel(policy: nn.Module) -> int:
    """Delete every compiled wrapper ``apply_accel`` installed; returns how many (0: already eager)."""
    found = list(_wrappers(policy))
    for module, attr in found:
        delattr(module, attr)
    return len(found)


def _clone_out(x: Any) -> Any:
    """Outputs of a CUDA-graph replay live in the graph's pool and the next replay overwrites them:
    every tensor is copied out (small: a step's velocity, a prefix's K/V)."""
    from torch.utils import _pytree

    return _pytree.tree_map_only(Tensor, lambda t: t.clone(), x)


def _install(part: AccelPart, name: str, applied: Applied, cfg: AccelConfig) -> None:
    fn = getattr(part.owner, part.method)
    compiled = torch.compile(
        fn,
        backend=cfg.backend,
        mode="reduce-overhead" if applied == "graph" else None,
        fullgraph=cfg.fullgraph,
        dynamic=False if part.static else None,
    )
    if applied == "graph":

        @functools.wraps(fn)
        def run(*args: Any, **kwargs: Any) -> Any:
            run.calls += 1  # type: ignore[attr-defined]
            torch.compiler.cudagraph_mark_step_begin()  # each call is a new step: no aliasing of outputs
            return _clone_out(compiled(*args, **kwargs))
    else:

        @functools.wraps(fn)
        def run(*args: Any, **kwargs: Any) -> Any:
            run.calls += 1  # type: ignore[attr-defined]
            return compiled(*args, **kwargs)

    run.calls = 0  # type: ignore[attr-defined]  # a declared part that never runs shows 0 here
    setattr(run, MARK, (name, applied))
    setattr(part.owner, part.method, run)


def _kernels(cfg: AccelConfig, device: torch.device) -> str:
    if cfg.kernels == "torch":
        return "torch (accel.kernels=torch)"
    if cfg.kernels == "triton":
        from plug_vla.accel import kernels

        if not kernels.available(device):
            raise ConfigError(
                f"accel.kernels=triton: the Triton kernels need a CUDA device (or TRITON_INTERPRET=1); "
                f"device is {device}. Use accel.kernels=auto or torch"
            )
    return (
        f"torch (accel.kernels={cfg.kernels}: no module of this policy selects a Triton kernel yet; "
        "the SmolVLA expert's kernels are the tuned path's)"
    )


def _resolve(cfg: AccelConfig, device: torch.device) -> tuple[str, str]:
    """(the mode taken, why) for the policy as a whole."""
    cuda = device.type == "cuda"
    if cfg.mode == "auto":
        if not cuda:
            return "off", f"auto on {device.type}: off (compiling for the CPU costs more than it saves here)"
        return "graph", "auto on CUDA: graph where a part is static, else compile"
    return cfg.mode, ""


def apply_accel(policy: nn.Module, cfg: AccelConfig, device: torch.device | str) -> AccelReport:
    """Make ``policy``'s ``predict_action`` take ``cfg``'s path on ``device``, part by part.

    Idempotent: earlier wrappers are removed first, so ``mode: off`` restores the eager modules.
    Compilation is lazy (the first call, and each new batch size, traces and compiles)."""
    dev = torch.device(device)
    remove_accel(policy)
    resolved, why_mode = _resolve(cfg, dev)
    report = AccelReport(cfg.mode, resolved, str(dev), cfg.backend, _kernels(cfg, dev))
    if why_mode:
        report.notes.append(why_mode)
    for name, part in policy_parts(policy).items():
        target = f"{type(part.owner).__name__}.{part.method}"
        applied: Applied
        if resolved == "off":
            applied = "eager"
            why = "accel.mode=off: the eager reference" if cfg.mode == "off" else "auto: off on this device"
        elif any(fnmatch.fnmatchcase(name, pat) for pat in cfg.skip):
            applied, why = "eager", "accel.skip"
        elif resolved == "graph" and dev.type != "cuda":
            applied, why = "compile", f"CUDA graphs need a CUDA device (device {dev})"
        elif resolved == "graph" and not part.static:
            applied, why = "compile", f"no CUDA graph: {part.note or 'shapes not declared static'}"
        else:
            applied = "graph" if resolved == "graph" else "compile"
            why = "" if applied == "graph" or part.static else part.note
        if applied != "eager":
            _install(part, name, applied, cfg)
        report.parts.append(PartResult(name, target, applied, why))
    if not report.parts:
        report.notes.append("the backbone and head declare no accel parts: eager")
    elif resolved != "off":
        report.notes.append("compiled lazily: the first call (and each new batch size) traces and compiles")
    for line in report.lines():
        log.info("accel: %s", line)
    return report


def accelerate(
    policy: Any,
    overrides: dict[str, Any] | None = None,
    device: torch.device | str | None = None,
    echo: Callable[[str], None] | None = print,
) -> AccelReport | None:
    """What the commands call after loading a policy: its recipe's ``accel`` section with the
    command line's ``overrides``, applied on ``device`` (default the policy's); the report is
    echoed when the command line set something or a fast path applied. None for a policy that is
    not a plug_vla composition (a lerobot policy directory in ``eval``)."""
    from plug_vla.accel.config import accel_config

    meta = getattr(policy, "meta", None)
    if not (hasattr(policy, "backbone") and hasattr(policy, "head")):
        accel_config({}, overrides)  # still validated
        if echo is not None and overrides:
            echo("accel: this policy is not a plug_vla composition; the accel section does not apply")
        return None
    cfg = accel_config(meta.recipe if meta is not None else {}, overrides)
    report = apply_accel(policy, cfg, device if device is not None else policy.device)
    if echo is not None and (overrides or report.resolved != "off"):  # else only in the log
        for line in report.lines():
            echo(f"accel: {line}")
    return report
