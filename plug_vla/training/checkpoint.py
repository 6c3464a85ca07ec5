"""Training checkpoints that survive a crash at any point, and resume exactly.

A checkpoint is a directory ``checkpoints/step{N:07d}/``: ``model.safetensors`` (the weights),
``trainer_state.pt`` (optimizer, LR scheduler, loop progress, callback, datamodule and data-loader
states, RNG states; plain tensors and containers, read back with ``torch.load(weights_only=True)``)
and a sha256 ``manifest.json``. It is written into a temporary sibling, fsynced and renamed
(``plug_vla.core.io.atomic_dir``); only then does ``checkpoints/latest`` move to it. A crash anywhere
leaves ``latest`` naming a complete, verified checkpoint; ``find_resume`` ignores and reports
everything else.

Strategies that write their own directory of shards (FSDP with ``state_dict_type: sharded``,
DeepSpeed; ``writes_shards``) get the same promises: every rank writes its shards into one
temporary directory, the ranks hash the files between them, and rank 0 writes a manifest over every
shard (the commit marker, written last), fsyncs and renames the directory into place. A missing or
altered shard then fails verification like any other file, and resume, fallback and pruning treat
sharded and single-file checkpoints alike.
"""

from __future__ import annotations

import json
import logging
import os
import random
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.fabric.plugins import CheckpointIO
from lightning.pytorch.callbacks import Checkpoint
from safetensors.torch import load_file, save_file

from plug_vla.core.io import (
    MANIFEST,
    TMP_PREFIX,
    IntegrityError,
    atomic_dir,
    atomic_write_text,
    commit_dir,
    fault_point,
    fsync_tree,
    sha256_file,
    verify_manifest,
)

log = logging.getLogger(__name__)

WEIGHTS = "model.safetensors"
STATE = "trainer_state.pt"
LATEST = "latest"
STEP_DIR = re.compile(r"^step(\d{7,})$")


class NonFiniteWeightsError(FloatingPointError):
    """A checkpoint would hold NaN or Inf weights; it is not written."""


def nonfinite_tensors(state: dict[str, torch.Tensor]) -> list[str]:
    return [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]


# -- RNG states ----------------------------------------------------------------------------------
def capture_rng() -> dict[str, Any]:
    """Python, NumPy, torch (CPU and every CUDA device) RNG states as weights_only-loadable data."""
    py = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "python": [int(py[0]), list(py[1]), py[2]],
        "numpy": {
            "kind": str(kind),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached": float(cached),
        },
        "torch": torch.get_rng_state(),
        "cuda": list(torch.cuda.get_rng_state_all()) if torch.cuda.is_available() else [],
    }


def restore_rng(state: dict[str, Any]) -> None:
    v, ints, gauss = state["python"]
    random.setstate((int(v), tuple(int(i) for i in ints), gauss))
    n = state["numpy"]
    np.random.set_state(
        (n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"])
    )
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        if len(state["cuda"]) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(state["cuda"])
        else:
            log.warning(
                "checkpoint holds CUDA RNG states of %d devices, this process sees %d: CUDA RNG not restored",
                len(state["cuda"]),
                torch.cuda.device_count(),
            )


# -- the directory format --------------------------------------------------------------------------
def writes_shards(strategy: Any) -> bool:
    """Whether every rank writes its own part of a checkpoint directory (DeepSpeed, FSDP with
    sharded state dicts, Lightning's ModelParallelStrategy) instead of handing one full state dict
    to the checkpoint I/O."""
    name = strategy if isinstance(strategy, str) else type(strategy).__name__.lower()
    if "deepspeed" in str(name):
        return True
    return (
        getattr(strategy, "_state_dict_type", "full") == "sharded"
        or getattr(strategy, "_save_distributed_checkpoint", False) is True
    )


class DirCheckpointIO(CheckpointIO):
    """Lightning's checkpoint I/O, writing and reading checkpoint directories (see module doc)."""

    @staticmethod
    def fits(strategy: Any) -> bool:
        """Strategies that hand one full state dict to the checkpoint I/O. Sharded ones write their
        own format; ``AtomicCheckpoint`` commits and manifests those directories itself."""
        return not writes_shards(strategy)

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any = None) -> None:
        path = Path(path)
        weights = {k: v.detach().cpu().contiguous() for k, v in checkpoint.get("state_dict", {}).items()}
        bad = nonfinite_tensors(weights)
        if bad:
            raise NonFiniteWeightsError(
                f"not writing checkpoint {path.name}: non-finite weights in {bad[:5]}"
            )
        rest = {k: v for k, v in checkpoint.items() if k != "state_dict"}
        with atomic_dir(path) as tmp:
            save_file(weights, str(tmp / WEIGHTS), metadata={"format": "plug_vla.checkpoint/1"})
            torch.save(rest, tmp / STATE)

    def load_checkpoint(
        self, path: Any, map_location: Any = None, weights_only: bool | None = None
    ) -> dict[str, Any]:
        return load_checkpoint(path, map_location=map_location)

    def remove_checkpoint(self, path: Any) -> None:
        shutil.rmtree(path, ignore_errors=True)


def load_checkpoint(path: str | Path, map_location: Any = "cpu") -> dict[str, Any]:
    """A checkpoint directory as Lightning's checkpoint dict; the manifest is verified first.

    Nothing is unpickled: the weights are safetensors and the rest loads with weights_only=True.
    """
    path = Path(path)
    if path.is_file():  # a plain Lightning .ckpt from elsewhere: still never unpickle arbitrary objects
        return torch.load(path, map_location=map_location, weights_only=True)
    manifest = verify_manifest(path)
    if manifest.get("kind") == "sharded":
        raise IntegrityError(
            f"{path}: a sharded checkpoint ({manifest.get('strategy')}, {manifest.get('world_size')} ranks); "
            "only its strategy reads it: resume it with run.resume (same strategy)"
        )
    ckpt = torch.load(path / STATE, map_location=map_location or "cpu", weights_only=True)
    dev = str(map_location) if isinstance(map_location, (str, torch.device)) else "cpu"
    ckpt["state_dict"] = load_file(str(path / WEIGHTS), device=dev)
    return ckpt


def verify_resume(path: str | Path) -> str:
    """A checkpoint directory named by ``run.resume`` is verified before anything reads it (a
    sharded one is read by its strategy, which checks nothing: a flipped byte would load)."""
    p = Path(path)
    if p.is_dir():
        verify_manifest(p)
    return str(path)


def step_of(path: Path) -> int | None:
    m = STEP_DIR.match(path.name)
    return int(m.group(1)) if m else None


def step_dirs(ckpt_dir: Path) -> list[Path]:
    """Checkpoint directories by step, oldest first (complete or not)."""
    if not ckpt_dir.is_dir():
        return []
    dirs = [p for p in ckpt_dir.iterdir() if p.is_dir() and step_of(p) is not None]
    return sorted(dirs, key=lambda p: step_of(p) or 0)


@dataclass
class ResumePoint:
    """Where ``run.resume=auto`` continues from, and what it ignored on the way (each reported)."""

    path: Path | None
    ignored: list[str] = field(default_factory=list)

    def report(self) -> None:
        for line in self.ignored:
            log.warning("resume: %s", line)
        if self.path is not None:
            log.warning("resume: from %s (step %s)", self.path, step_of(self.path))


def find_resume(ckpt_dir: str | Path, clean: bool = True) -> ResumePoint:
    """The checkpoint ``latest`` names if it verifies, else the newest one that does.

    Temporary directories left by a crash during a save are incomplete by construction: reported
    and (``clean``) removed. Step directories newer than ``latest`` exist when a crash hit after the
    rename but before the pointer moved; they are complete but were never committed, so they are
    reported and ignored (the next save of that step replaces them).
    """
    ckpt_dir = Path(ckpt_dir)
    point = ResumePoint(None)
    if not ckpt_dir.is_dir():
        return point
    for tmp in sorted(p for p in ckpt_dir.iterdir() if p.name.startswith(TMP_PREFIX)):
        point.ignored.append(
            f"{tmp.name}: incomplete (a save was interrupted)" + ("; removed" if clean else "")
        )
        if clean:
            shutil.rmtree(tmp, ignore_errors=True) if tmp.is_dir() else tmp.unlink(missing_ok=True)
    latest_file = ckpt_dir / LATEST
    dirs = step_dirs(ckpt_dir)
    failed: set[str] = set()
    if latest_file.is_file():
        name = latest_file.read_text().strip()
        try:
            verify_manifest(ckpt_dir / name)
            point.path = ckpt_dir / name
        except (IntegrityError, OSError, ValueError) as e:
            point.ignored.append(f"latest names {name}, which fails verification ({e}); falling back")
            failed.add(name)
    if point.path is None:
        for d in reversed(dirs):
            if d.name in failed:
                continue
            try:
                verify_manifest(d)
                point.path = d
                break
            except (IntegrityError, OSError, ValueError) as e:
                point.ignored.append(f"{d.name}: {e}; ignored")
                failed.add(d.name)
    if point.path is not None:
        cur = step_of(point.path) or 0
        for d in dirs:
            if (step_of(d) or 0) > cur and d.name not in failed:
                point.ignored.append(
                    f"{d.name}: newer than {point.path.name} but never committed "
                    "(the save was interrupted before `latest` moved); ignored"
                )
    return point


# -- the callback ----------------------------------------------------------------------------------
class AtomicCheckpoint(Checkpoint):
    """Save every ``every_n_steps`` optimizer steps and at the end; move ``latest``; keep ``keep``.

    A ``Checkpoint`` subclass, so Lightning runs it after every other callback at a step (their
    state, e.g. SimEvalCallback's evaluated steps, is then current). It also carries the RNG
    states, restored when training starts again, after everything a restart does before the first
    batch. Non-finite weights are never written: the save is skipped and logged.
    """

    def __init__(self, dirpath: str | Path, every_n_steps: int = 0, keep: int = 2) -> None:
        self.dirpath = Path(dirpath)
        self.every = int(every_n_steps)
        self.keep = int(keep)
        self.last_saved: int | None = None
        self.skipped_nonfinite: list[int] = []
        self._rng: list[dict[str, Any]] | None = None
        self._rng_to_restore: list[dict[str, Any]] | None = None

    # -- state ------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"rng": self._rng if self._rng is not None else [capture_rng()], "last_saved": self.last_saved}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._rng_to_restore = state_dict.get("rng")
        self.last_saved = state_dict.get("last_saved")

    # -- hooks ------------------------------------------------------------------------------------
    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        states = self._rng_to_restore
        self._rng_to_restore = None
        if not states:
            return
        if len(states) == trainer.world_size:
            restore_rng(states[trainer.global_rank])
        else:
            log.warning(
                "checkpoint holds RNG states of %d ranks, this run has %d: RNG streams start fresh "
                "(the run will not match an uninterrupted one)",
                len(states),
                trainer.world_size,
            )

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        if trainer.sanity_checking:
            return
        fault_point("after_step")  # tests: a SIGKILL mid-epoch, outside any save
        step = trainer.global_step
        at_end = trainer.max_steps > 0 and step >= trainer.max_steps
        if step > 0 and ((self.every > 0 and step % self.every == 0) or at_end):
            self.save(trainer, pl_module)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.global_step > 0 and self.last_saved != trainer.global_step:
            self.save(trainer, pl_module)  # training ended otherwise than at max_steps (max_epochs)

    # -- saving -----------------------------------------------------------------------------------
    def save(self, trainer: L.Trainer, pl_module: L.LightningModule) -> Path | None:
        step = trainer.global_step
        if self.last_saved == step and (self.dirpath / f"step{step:07d}").exists():
            return None
        bad = [
            n
            for n, t in pl_module.state_dict().items()
            if t.is_floating_point() and not torch.isfinite(t).all()
        ]
        if bad:
            log.error("not writing the checkpoint at step %d: non-finite weights in %s", step, bad[:5])
            self.skipped_nonfinite.append(step)
            return None
        self._rng = self._gather_rng(trainer)
        path = self.dirpath / f"step{step:07d}"
        try:
            if writes_shards(trainer.strategy):
                save_sharded(trainer, path)
            else:
                trainer.save_checkpoint(path, weights_only=False)
        finally:
            self._rng = None
        if trainer.is_global_zero:
            fault_point("before_latest")
            atomic_write_text(self.dirpath / LATEST, path.name + "\n")
            self._prune(keep_also=path)
        trainer.strategy.barrier("plug_vla.training.checkpoint")
        self.last_saved = step
        return path

    @staticmethod
    def _gather_rng(trainer: L.Trainer) -> list[dict[str, Any]]:
        mine = capture_rng()
        if trainer.world_size <= 1 or not torch.distributed.is_initialized():
            return [mine]
        out: list[Any] = [None] * trainer.world_size
        torch.distributed.all_gather_object(out, mine)
        return out

    def _prune(self, keep_also: Path) -> None:
        if self.keep < 0:
            return
        complete = [d for d in step_dirs(self.dirpath) if (d / "manifest.json").exists()]
        keep = {keep_also, *complete[-max(1, self.keep) :]}
        for d in complete:
            if d not in keep:
                shutil.rmtree(d, ignore_errors=True)


# -- sharded checkpoints ---------------------------------------------------------------------------
def _all_gather(obj: Any, world: int) -> list[Any]:
    if world <= 1 or not torch.distributed.is_initialized():
        return [obj]
    out: list[Any] = [None] * world
    torch.distributed.all_gather_object(out, obj)
    return out


def save_sharded(trainer: L.Trainer, final: Path) -> None:
    """Every rank's shards into one temporary directory, then a manifest over all of them, then the
    rename (module doc). A collective: every rank calls it. Fault points, in order: ``after_shards``
    (every rank: shards written, nothing hashed), then rank 0's ``after_write`` (manifest written),
    ``after_fsync``, ``before_rename``, ``after_rename``."""
    strategy = trainer.strategy
    rank, world = trainer.global_rank, trainer.world_size
    name = f"{TMP_PREFIX}{final.name}-{os.getpid()}-{time.monotonic_ns()}" if rank == 0 else None
    tmp = final.parent / str(strategy.broadcast(name))
    if rank == 0:
        tmp.mkdir(parents=True)
    strategy.barrier("plug_vla.checkpoint.shards_dir")
    try:
        trainer.save_checkpoint(tmp, weights_only=False)  # every rank writes; ends at a barrier
        fault_point("after_shards")
        files = strategy.broadcast(
            sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*") if p.is_file()) if rank == 0 else None
        )
        mine = {}
        for rel in files[rank::world]:  # the ranks hash the shards between them
            p = tmp / rel
            with open(p, "rb") as f:
                os.fsync(f.fileno())
            mine[rel] = {"sha256": sha256_file(p), "bytes": p.stat().st_size}
        parts = _all_gather(mine, world)
        if rank == 0:
            listed = {k: v for part in parts for k, v in part.items()}
            missing = sorted(set(files) - set(listed))
            if missing:
                raise IntegrityError(f"{tmp}: shards not hashed by any rank: {missing[:5]}")
            manifest = {
                "format": "plug_vla/1",
                "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "kind": "sharded",
                "strategy": type(strategy).__name__,
                "world_size": world,
                "files": dict(sorted(listed.items())),
            }
            (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1))
            fault_point("after_write")
            fsync_tree(tmp)
            fault_point("after_fsync")
            commit_dir(
                tmp, final
            )  # over an uncommitted directory of this step (a crash before `latest` moved)
    except BaseException:
        if rank == 0:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
