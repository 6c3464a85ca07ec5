"""What a component offers the generic fast path: its hot methods, named, with their shape promise.

Why a declaration and not a guess: only the component knows which of its methods ``predict_action``
runs (a flow head's denoising step, a backbone's vision tower) and whether their shapes are the same
every call (needed for CUDA-graph capture). ``Backbone.accel_parts`` / ``Head.accel_parts`` return
these; ``plug_vla.accel.generic.apply_accel`` compiles each in place on the component itself, so
there is never a second copy of a layer. Light on purpose: components import it.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import nn

__all__ = ["AccelPart", "child_parts"]


@dataclass(frozen=True)
class AccelPart:
    """``owner.<method>`` is compiled in place (an instance attribute shadows the class's method).

    ``static``: same shapes, no host syncs, no Python-data outputs on every call for a given policy
    and batch size, so CUDA-graph capture applies; ``note`` says why not when it is False."""

    owner: nn.Module
    method: str = "forward"
    static: bool = False
    note: str = ""


_CONTAINERS = (nn.ModuleList, nn.ModuleDict, nn.ParameterList, nn.ParameterDict)


def child_parts(module: nn.Module, note: str = "") -> dict[str, AccelPart]:
    """The default declaration: every direct child module with its own forward and parameters, not
    static (the component did not promise fixed shapes), so the generic path compiles but never
    graphs them. Components override ``accel_parts`` to name better pieces."""
    why = note or f"{type(module).__name__} declares no static parts (default: its child modules)"
    return {
        name: AccelPart(child, "forward", static=False, note=why)
        for name, child in module.named_children()
        if not isinstance(child, _CONTAINERS) and any(True for _ in child.parameters())
    }
