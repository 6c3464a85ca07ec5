"""Atomic directory writes and sha256 manifests.

A policy directory or checkpoint is written into a temporary sibling, every file fsynced, then
renamed into place, so a crash at any point leaves the previous one intact. safetensors catches
truncation but not flipped bytes, hence the manifest.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path

MANIFEST = "manifest.json"
TMP_PREFIX = ".tmp-"

# Fault-injection hook for tests: called with a point name during atomic writes.
_FAULT_HOOK: Callable[[str], None] | None = None


class IntegrityError(RuntimeError):
    """A file in a policy directory or checkpoint does not match its manifest."""


def set_fault_hook(hook: Callable[[str], None] | None) -> None:
    global _FAULT_HOOK
    _FAULT_HOOK = hook


# Named points, in the order a checkpoint save passes them (``before_latest`` is the checkpoint
# callback's, after the directory is in place and before the ``latest`` pointer moves).
FAULT_POINTS = ("after_write", "after_fsync", "before_rename", "after_rename", "before_latest")
_FAULT_COUNTS: dict[str, int] = {}


def fault_point(name: str) -> None:
    """A place where tests crash the process for real.

    ``PLUG_VLA_FAULT_AT=<name>`` SIGKILLs this process the first time it reaches ``name``;
    ``<name>:<n>`` the n-th time (the second checkpoint save, say, so that a previous one exists).
    """
    if _FAULT_HOOK is not None:
        _FAULT_HOOK(name)
    env = os.environ.get("PLUG_VLA_FAULT_AT")
    if not env:
        return
    want, _, nth = env.partition(":")
    if want != name:
        return
    _FAULT_COUNTS[name] = _FAULT_COUNTS.get(name, 0) + 1
    if _FAULT_COUNTS[name] == int(nth or 1):
        os.kill(os.getpid(), 9)


def sha256_file(path: Path, bufsize: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(bufsize):
            h.update(chunk)
    return h.hexdigest()


def fsync_dir(path: Path) -> None:
    """Make a directory's entries (a rename into it, a new file) durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(path: Path) -> None:
    for p in sorted(path.rglob("*")):
        if p.is_file():
            with open(p, "rb") as f:
                os.fsync(f.fileno())
    for d in [path, *[p for p in path.rglob("*") if p.is_dir()]]:
        fsync_dir(d)


def write_manifest(path: Path, extra: dict | None = None) -> dict:
    files = {
        str(p.relative_to(path)): {"sha256": sha256_file(p), "bytes": p.stat().st_size}
        for p in sorted(path.rglob("*"))
        if p.is_file() and p.name != MANIFEST
    }
    manifest = {"format": "plug_vla/1", "created": time.strftime("%Y-%m-%dT%H:%M:%S"), "files": files}
    if extra:
        manifest.update(extra)
    (path / MANIFEST).write_text(json.dumps(manifest, indent=1))
    return manifest


def verify_manifest(path: Path) -> dict:
    """Check every file against the manifest; raise IntegrityError naming the first bad file."""
    mpath = path / MANIFEST
    if not mpath.exists():
        raise IntegrityError(f"{path}: no {MANIFEST} (incomplete or not a plug_vla directory)")
    manifest = json.loads(mpath.read_text())
    for rel, info in manifest["files"].items():
        p = path / rel
        if not p.exists():
            raise IntegrityError(f"{p}: listed in the manifest but missing")
        size = p.stat().st_size
        if size != info["bytes"]:
            raise IntegrityError(f"{p}: size {size} != manifest {info['bytes']} (truncated or altered)")
        if sha256_file(p) != info["sha256"]:
            raise IntegrityError(f"{p}: sha256 mismatch (corrupted: flipped or altered bytes)")
    return manifest


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(str(a)), at_fdcwd, os.fsencode(str(b)), rename_exchange)
    return rc == 0


def commit_dir(tmp: Path, final: Path) -> None:
    """Move a written, synced directory into place: atomically over an existing ``final`` where the
    kernel can exchange them (else the old one is set aside first), the parent synced, the old removed."""
    old = None
    fault_point("before_rename")
    if final.exists():
        if _exchange(tmp, final):  # one atomic step: `final` is the old or the new, never missing
            old = tmp
        else:  # no renameat2: a short window in which `final` is missing (the old one kept aside)
            old = final.parent / f"{TMP_PREFIX}old-{final.name}-{os.getpid()}-{time.monotonic_ns()}"
            os.replace(final, old)
            os.replace(tmp, final)
    else:
        os.replace(tmp, final)
    fault_point("after_rename")
    fsync_dir(final.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def atomic_dir(final: Path, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary sibling to write into; on success fsync, manifest, and rename to ``final``."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f"{TMP_PREFIX}{final.name}-{os.getpid()}-{time.monotonic_ns()}"
    tmp.mkdir()
    try:
        yield tmp
        write_manifest(tmp)
        fault_point("after_write")
        fsync_tree(tmp)
        fault_point("after_fsync")
        if final.exists() and not overwrite:
            raise FileExistsError(final)
        commit_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write a small file (a ``latest`` pointer) atomically: temp file, fsync, rename, fsync the dir."""
    path = Path(path)
    tmp = path.parent / f"{TMP_PREFIX}{path.name}-{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)
