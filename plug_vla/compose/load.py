"""One loader for every path that names a policy: eval, serve, predict and export all call it.

A path is one of

- a **policy directory** (``config.json`` + ``manifest.json``): ``VLAPolicy.from_dir``;
- a **training checkpoint**: a checkpoint directory ``<run>/checkpoints/step{N:07d}/``
  (``model.safetensors`` + ``trainer_state.pt`` + ``manifest.json``, see
  ``plug_vla/training/checkpoint.py``) or a plain Lightning ``.ckpt`` file. Its weights are the
  LightningModule's ``state_dict`` (the keys a policy directory holds); the component configs and
  the recipe are its hyper-parameters; the normalization stats and component assets (tokenizers)
  are what ``VLAPolicy.on_save_checkpoint`` adds under ``CKPT_KEY``;
- a **run directory** (``policy/`` or ``checkpoints/`` inside; checked before a policy directory,
  since a run keeps its ``config.json`` at its top too): its final ``policy/`` when
  training finished, else the checkpoint ``checkpoints/latest`` names if it verifies, else the
  newest one that does; a ``checkpoints/`` folder itself means the same newest verified checkpoint.

Nothing is unpickled: weights are safetensors and ``trainer_state.pt`` loads with
``weights_only=True``, after the manifest verified every byte.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from safetensors.torch import load_file

from plug_vla.compose.components import build_components
from plug_vla.compose.policy import CKPT_KEY, OptimConfig, PolicyMeta, VLAPolicy
from plug_vla.core.io import IntegrityError, verify_manifest

# the checkpoint directory format of plug_vla/training/checkpoint.py (that layer sits above this one)
CKPT_WEIGHTS = "model.safetensors"
CKPT_STATE = "trainer_state.pt"
CKPT_LATEST = "latest"


@dataclass(frozen=True)
class PolicySource:
    """What a user's path resolved to. ``path``: the policy directory, checkpoint directory or file."""

    kind: Literal["policy", "checkpoint"]
    path: Path
    given: Path
    note: str = ""  # how a run directory was resolved, for the user

    @property
    def label(self) -> str:
        """A short name for outputs: ``policy`` or the checkpoint's ``step0000300``."""
        return self.path.stem if self.kind == "checkpoint" else self.path.name

    @property
    def run_dir(self) -> Path:
        """The folder outputs go beside: the run directory of a run's policy or checkpoint."""
        if self.kind == "checkpoint" and self.path.parent.name == "checkpoints":
            return self.path.parent.parent
        return self.path.parent


def _is_policy_dir(p: Path) -> bool:
    return p.is_dir() and (p / "config.json").is_file()


def _is_checkpoint_dir(p: Path) -> bool:
    return p.is_dir() and (p / CKPT_STATE).is_file()


def latest_checkpoint(ckpt_dir: Path) -> Path | None:
    """The checkpoint ``latest`` names if it verifies, else the newest step directory that does."""
    named = ckpt_dir / CKPT_LATEST
    order: list[Path] = []
    if named.is_file():
        order.append(ckpt_dir / named.read_text().strip())
    steps = sorted(
        (p for p in ckpt_dir.iterdir() if p.is_dir() and p.name.startswith("step") and p.name[4:].isdigit()),
        key=lambda p: int(p.name[4:]),
        reverse=True,
    )
    for p in order + steps:
        try:
            verify_manifest(p)
            return p
        except (IntegrityError, OSError, ValueError):
            continue
    return None


def resolve_policy_path(path: str | Path) -> PolicySource:
    """Classify ``path`` (see the module docstring); a clear error naming it when it is none of them."""
    given = Path(path)
    if not given.exists():
        raise FileNotFoundError(f"{given}: no such policy directory, checkpoint or run directory")
    if _is_checkpoint_dir(given) or (given.is_file() and given.suffix == ".ckpt"):
        return PolicySource("checkpoint", given, given)
    if given.is_dir() and given.name == "checkpoints" and not (given / "checkpoints").is_dir():
        ckpt = latest_checkpoint(given)
        if ckpt is None:
            raise FileNotFoundError(f"{given}: no checkpoint in it verifies (see docs/FAULTS.md)")
        return PolicySource("checkpoint", ckpt, given, f"{given}: newest verified checkpoint {ckpt.name}")
    if given.is_dir() and ((given / "policy").is_dir() or (given / "checkpoints").is_dir()):
        if _is_policy_dir(given / "policy") and (given / "policy" / "manifest.json").is_file():
            return PolicySource("policy", given / "policy", given, f"run {given}: its final policy/")
        ckpt = latest_checkpoint(given / "checkpoints") if (given / "checkpoints").is_dir() else None
        if ckpt is None:
            raise FileNotFoundError(
                f"{given}: a run directory without a final policy/ and without a checkpoint that verifies"
            )
        return PolicySource(
            "checkpoint", ckpt, given, f"run {given}: no final policy/, its latest checkpoint {ckpt.name}"
        )
    if _is_policy_dir(given):  # after the run directory: a run keeps its config.json at its top too
        return PolicySource("policy", given, given)
    raise FileNotFoundError(
        f"{given} is neither a policy directory (config.json), a training checkpoint "
        f"({CKPT_STATE} + {CKPT_WEIGHTS}, or a .ckpt file) nor a run directory (policy/ or checkpoints/)"
    )


def read_checkpoint(path: str | Path, map_location: str = "cpu") -> dict[str, Any]:
    """A checkpoint as Lightning's dict (``state_dict`` included); a directory's manifest first."""
    path = Path(path)
    if path.is_file():
        return torch.load(path, map_location=map_location, weights_only=True)
    verify_manifest(path)
    ckpt = torch.load(path / CKPT_STATE, map_location=map_location, weights_only=True)
    ckpt["state_dict"] = load_file(str(path / CKPT_WEIGHTS), device=map_location)
    return ckpt


def policy_from_checkpoint(path: str | Path, map_location: str = "cpu") -> VLAPolicy:
    """Rebuild the policy a checkpoint was written from: configs, stats, assets, then strict weights."""
    path = Path(path)
    ckpt = read_checkpoint(path, map_location)
    hp = ckpt.get("hyper_parameters") or {}
    meta, extra = hp.get("meta"), ckpt.get(CKPT_KEY)
    if not meta or not extra or "state_dict" not in ckpt:
        raise IntegrityError(
            f"{path}: this checkpoint does not carry a plug_vla policy's component configs, stats and "
            f"assets (hyper_parameters.meta and {CKPT_KEY!r}; checkpoints written before they were "
            "stored, or by another program); load the run's policy/ directory instead"
        )
    with tempfile.TemporaryDirectory(prefix="plug_vla_ckpt_assets_") as tmp:
        assets = Path(tmp) / "assets"
        for part in ("backbone", "head"):
            (assets / part).mkdir(parents=True)
        for rel, data in extra.get("assets", {}).items():
            f = assets / rel
            if ".." in Path(rel).parts or Path(rel).is_absolute():
                raise IntegrityError(f"{path}: asset path {rel!r} leaves the assets folder")
            f.parent.mkdir(parents=True, exist_ok=True)
            f.write_bytes(data)
        backbone, head, embodiment = build_components(
            meta["backbone"],
            meta["head"],
            meta["embodiment"],
            stats=json.loads(extra["stats"]),
            assets=assets,
        )
    o = dict(hp.get("optim") or {})
    if "betas" in o:
        o["betas"] = tuple(o["betas"])
    policy = VLAPolicy(
        backbone,
        head,
        embodiment,
        OptimConfig(**o),
        PolicyMeta(meta["backbone"], meta["head"], meta["embodiment"], meta.get("recipe") or {}),
    )
    policy.load_state_strict(ckpt["state_dict"], str(path))
    policy.eval()
    dm = ckpt.get("VLADataModule") or {}
    policy.checkpoint_info = {  # what predict and export need from the run
        "path": str(path),
        "global_step": ckpt.get("global_step"),
        "val_episodes": dm.get("val_episodes"),
        "assets": dict(extra.get("assets", {})),
    }
    return policy


def load_policy(path: str | Path | PolicySource, map_location: str = "cpu") -> VLAPolicy:
    """A policy directory, checkpoint or run directory -> VLAPolicy in eval mode."""
    src = path if isinstance(path, PolicySource) else resolve_policy_path(path)
    if src.kind == "policy":
        return VLAPolicy.from_dir(src.path, map_location=map_location)
    return policy_from_checkpoint(src.path, map_location=map_location)


def export_policy(path: str | Path | PolicySource, out: str | Path) -> Path:
    """Write what training's final ``policy/`` holds, from a checkpoint (or any path ``load_policy`` takes)."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"export: {out} exists and is not empty; pick a new directory")
    policy = load_policy(path)
    info = policy.checkpoint_info or {}
    return policy.save_policy_dir(out, assets=info.get("assets"))  # assets: the checkpoint's own bytes
