"""``plug-vla`` in a fresh process forked from one that has already imported torch, Lightning and
transformers: the suite's CLI runs without paying those imports (10-20 s a process on 2 cores) each time.

Each call is still its own process (its own pid, environment, cwd, exit status, signals, stdout and
stderr at the file-descriptor level), started by Python's ``forkserver`` with the heavy third-party
modules preloaded and none of plug_vla: the registry, entry points, plugins on ``PYTHONPATH`` and every
plug_vla import happen in the child as they do in ``python -m plug_vla.cli``. What this does not
exercise is plug_vla's own import of those libraries in a cold interpreter; the tests of the installed
wheel and of ``--help`` keep real ``python -m`` processes for that (``tests/conftest.py:run_cli_cold``).
``PLUG_VLA_TEST_FORK=0`` turns it off.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

# Imported by the fork server before it forks: read no per-test environment at import (mujoco reads
# MUJOCO_GL, so it is left out) and start no threads.
PRELOAD = [
    "numpy",
    "torch",
    "torchvision",
    "lightning",
    "transformers",
    "timm",
    "omegaconf",
    "hydra",
    "pandas",
    "pyarrow",
    "datasets",
    "lerobot.datasets.lerobot_dataset",
]

_REPO = Path(__file__).resolve().parents[1]
_ctx: multiprocessing.context.ForkServerContext | None = None


def enabled() -> bool:
    return os.environ.get("PLUG_VLA_TEST_FORK", "1") != "0" and sys.platform == "linux"


def _context() -> multiprocessing.context.ForkServerContext:
    global _ctx
    if _ctx is None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        _ctx = ctx
    return _ctx


def _child(argv: list[str], env: dict[str, str], cwd: str, out: str, err: str) -> None:
    """Runs in the forked process: become ``python -m plug_vla.cli <argv>`` and exit with its code."""
    for fd, path in ((1, out), (2, err)):
        f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(f, fd)
        os.close(f)
    sys.stdout = open(1, "w", encoding="utf-8", errors="backslashreplace", closefd=False)  # noqa: SIM115
    sys.stderr = open(2, "w", encoding="utf-8", errors="backslashreplace", closefd=False, buffering=1)  # noqa: SIM115
    os.environ.clear()
    os.environ.update(env)
    os.chdir(cwd)
    # ``python -m`` puts the working directory first, then PYTHONPATH, then the interpreter's own
    # entries; the fork inherited pytest's path (the repository root first), which a user has not.
    extra = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    own = [p for p in sys.path if p and Path(p).resolve() != _REPO and p not in extra]
    sys.path[:] = [cwd, *extra, *own]
    if "OMP_NUM_THREADS" in env:
        import torch

        torch.set_num_threads(int(env["OMP_NUM_THREADS"]))
    for sig in (signal.SIGINT, signal.SIGTERM):  # a fresh interpreter's handlers
        signal.signal(sig, signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL)
    import atexit
    import runpy
    import traceback

    code: int | str | None = 0
    try:
        sys.argv = ["-m", *argv]
        runpy.run_module("plug_vla.cli", run_name="__main__", alter_sys=True)
    except SystemExit as e:
        code = e.code
    except KeyboardInterrupt:
        traceback.print_exc()
        code = 128 + signal.SIGINT
    except BaseException:  # as the interpreter prints an uncaught exception
        traceback.print_exc()
        code = 1
    try:
        atexit._run_exitfuncs()
    finally:
        if isinstance(code, str):
            print(code, file=sys.stderr)
            code = 1
        for s in (sys.stdout, sys.stderr):
            try:
                s.flush()
            except Exception:
                pass
        os._exit(int(code or 0))


def run(
    argv: Sequence[str], env: Mapping[str, str], cwd: str | Path, timeout: float
) -> subprocess.CompletedProcess[str]:
    """``subprocess.run([python, -m, plug_vla.cli, *argv], capture_output=True, text=True, ...)``."""
    with tempfile.TemporaryDirectory(prefix="plug_vla_cli_") as d:
        out, err = os.path.join(d, "stdout"), os.path.join(d, "stderr")
        p = _context().Process(target=_child, args=(list(argv), dict(env), str(cwd), out, err))
        p.start()
        p.join(timeout)
        if p.is_alive():
            p.kill()
            p.join()
            raise subprocess.TimeoutExpired([sys.executable, "-m", "plug_vla.cli", *argv], timeout)
        stdout = Path(out).read_text(errors="backslashreplace") if os.path.exists(out) else ""
        stderr = Path(err).read_text(errors="backslashreplace") if os.path.exists(err) else ""
    return subprocess.CompletedProcess(
        [sys.executable, "-m", "plug_vla.cli", *argv], int(p.exitcode or 0), stdout, stderr
    )
