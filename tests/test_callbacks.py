"""SimEvalCallback through the real CLI: rows at k and 2k, an mp4 each, exact behaviour across a kill."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from plug_vla.training.checkpoint import load_checkpoint
from tests.conftest import REPO, run_cli

FAST = [
    "backbone.preset=tiny",
    "head.hidden=64",
    "head.n_layers=1",
    "data.batch_size=8",
    "sim.max_steps=15",
    "eval.episodes=2",
    "trainer.enable_progress_bar=false",
    "trainer.log_every_n_steps=1",
]


def _cmd(ds: Path, run: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "plug_vla.cli",
        "train",
        "demo/pick",
        f"++data.datasets=[{{root: '{ds}', repo_id: local/demo_pick}}]",
        f"++run.dir='{run}'",
        *FAST,
        *extra,
    ]


def _eval_rows(run: Path) -> list[int]:
    with open(run / "logs" / "metrics.csv") as f:
        return [int(r["step"]) for r in csv.DictReader(f) if r.get("eval/success_rate")]


def _history(ckpt: Path) -> list[int]:
    state = load_checkpoint(ckpt)  # verified manifest; torch.load(weights_only=True) inside
    cb = next(v for k, v in state["callbacks"].items() if "SimEvalCallback" in k)
    return [row["step"] for row in cb["history"]]


def test_eval_rows_and_videos_at_k_and_2k(tiny_demo_dataset: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    r = run_cli(*_cmd(tiny_demo_dataset, run, "trainer.max_steps=6", "eval.every_n_steps=3")[3:])
    assert r.returncode == 0, r.stderr[-3000:]
    assert _eval_rows(run) == [3, 6]
    for step in (3, 6):
        assert (run / "eval" / f"step{step:07d}.mp4").stat().st_size > 0
        assert (run / "eval" / f"step{step:07d}.json").exists()


def test_kill_and_resume_neither_repeats_nor_skips(tiny_demo_dataset: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    args = [
        "trainer.max_steps=40",
        "eval.every_n_steps=20",
        "trainer.checkpoint_every_n_steps=25",
        "trainer.keep_checkpoints=-1",
    ]
    proc = subprocess.Popen(
        _cmd(tiny_demo_dataset, run, *args),
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    ckpt = run / "checkpoints" / "step0000025"
    latest = run / "checkpoints" / "latest"
    t0 = time.time()
    while (
        proc.poll() is None
        and time.time() - t0 < 600
        and not (latest.exists() and latest.read_text().strip() == ckpt.name)
    ):
        time.sleep(0.05)
    assert ckpt.exists(), proc.stderr.read()[-3000:] if proc.stderr else ""
    os.killpg(proc.pid, signal.SIGKILL)  # committed at 25: the kill lands between the two evaluations
    proc.wait()
    assert not (run / "eval" / "step0000040.json").exists(), "the run finished before it was killed"
    assert _history(ckpt) == [20]
    r = run_cli(*_cmd(tiny_demo_dataset, run, *args, "run.resume=auto")[3:])
    assert r.returncode == 0, r.stderr[-3000:]
    assert _history(run / "checkpoints" / latest.read_text().strip()) == [20, 40]
    assert (run / "eval" / "step0000020.mp4").exists() and (run / "eval" / "step0000040.mp4").exists()
