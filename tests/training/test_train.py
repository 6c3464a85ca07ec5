"""A failed or interrupted training run keeps its run directory and says where it is; Ctrl-C
checkpoints the step it reached and prints the command that resumes it (exit status 130)."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import REPO


def _overrides(ds: Path, run: Path, *extra: str) -> list[str]:
    return [
        f"++data.datasets=[{{root: '{ds}', repo_id: local/demo_pick}}]",
        f"++run.dir={run}",
        "backbone.preset=tiny",
        "trainer.enable_progress_bar=false",
        *extra,
    ]


def test_sigint_checkpoints_the_step_and_prints_the_resume_command(
    tiny_demo_dataset: Path, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    args = ["train", "demo/pick", *_overrides(tiny_demo_dataset, run, "trainer.max_steps=100000")]
    p = subprocess.Popen(
        [sys.executable, "-m", "plug_vla.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=str(REPO),
        env=dict(os.environ),
    )
    steps = run / "steps.jsonl"
    try:
        deadline = time.monotonic() + 600
        while not (steps.exists() and steps.read_text().strip()):  # one step trained
            assert p.poll() is None, p.communicate()[1][-3000:]
            assert time.monotonic() < deadline, "no training step within 10 minutes"
            time.sleep(0.2)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err[-3000:]
    line = next(ln for ln in err.splitlines() if ln.startswith("interrupted at step "))
    step = int(line.split()[3].rstrip(","))
    assert step >= 1
    logged = [json.loads(ln)["step"] for ln in steps.read_text().splitlines()]
    assert max(logged) == step  # the step it names is the last one trained
    cmd = shlex.split(line.split(", resume with ", 1)[1])
    assert cmd[:3] == ["plug-vla", "train", "demo/pick"]
    assert cmd[3:] == [a for a in args[2:] if not a.startswith("++run.dir=")] + [
        f"++run.dir={run.resolve()}",
        "++run.resume=auto",
    ]
    # the run directory, and the checkpoint at that very step that run.resume=auto continues from
    names = {x.name for x in run.iterdir()}
    assert {"config.json", "logs", "steps.jsonl", "checkpoints", "interrupted.txt"} <= names, names
    assert (run / "checkpoints" / "latest").read_text().strip() == f"step{step:07d}"
    assert (run / "checkpoints" / f"step{step:07d}" / "manifest.json").exists()
    assert (run / "interrupted.txt").read_text().startswith(line)
    assert "Traceback" not in err and not (run / "policy").exists()


def test_failure_before_the_first_checkpoint_keeps_the_run_dir(
    tiny_demo_dataset: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capfd: pytest.CaptureFixture[str],
) -> None:
    """A NaN at step 1 with optim.nonfinite=stop (the fault injection of docs/FAULTS.md) fails the
    run before any checkpoint: the directory stays, with the error written into it."""
    from plug_vla.compose.policy import NonFiniteLossError
    from plug_vla.compose.recipes import compose_recipe, resolve
    from plug_vla.training.train import ERROR_FILE, train

    run = tmp_path / "run"
    ov = _overrides(tiny_demo_dataset, run, "trainer.max_steps=3", "optim.nonfinite=stop")
    cfg = resolve(compose_recipe("demo/pick", ov))
    monkeypatch.setenv("PLUG_VLA_FAULT_NAN_AT", "1")
    with pytest.raises(NonFiniteLossError):
        train(cfg, quiet=True)
    assert not (run / "checkpoints").exists() or not any((run / "checkpoints").iterdir())
    assert (run / "config.json").exists() and (run / "logs").is_dir()
    text = (run / ERROR_FILE).read_text()
    assert text.startswith("training failed at step 0") and "NonFiniteLossError: non-finite loss" in text
    assert f"run directory kept: {run}" in capfd.readouterr().err
