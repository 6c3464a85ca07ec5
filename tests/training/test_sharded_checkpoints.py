"""Sharded checkpoints (FSDP ``state_dict_type: sharded``, DeepSpeed) and DDP with parameters that
get no gradient, in one real 2-process gloo run on the CPU (tests/training/sharded_worker.py).

The ranks write torch.distributed.checkpoint shards (DTensors split over the two ranks) through
plug_vla's AtomicCheckpoint; the run is SIGKILLed during a save (after both shards are written,
before the manifest), a committed checkpoint then loses a shard, and ``run.resume=auto`` must fall
back past it, resume, redo the lost steps exactly and prune. The model's LM head never gets a
gradient: plug_vla's DDP strategy must find that and train anyway.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import torch

from plug_vla.training.checkpoint import find_resume, step_dirs
from tests.conftest import REPO


def _full_tensors(ckpt: Path, out: Path) -> dict[str, torch.Tensor]:
    """Every tensor of a DCP checkpoint, whole, read without a process group (torch's converter:
    a reader independent of the strategy that wrote it)."""
    from torch.distributed.checkpoint.format_utils import dcp_to_torch_save

    dcp_to_torch_save(ckpt, out)
    state = torch.load(out, weights_only=True)
    return {f"{top}.{k}": v for top, d in state.items() for k, v in d.items()}


def test_sharded_checkpoint_kill_fallback_resume_prune_and_ddp_unused_params(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.training.sharded_worker"],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )

    def job(**kw: Any) -> list[int]:
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(json.dumps(kw) + "\n")
        proc.stdin.flush()
        return json.loads(proc.stdout.readline())["exit"]

    run, ck = tmp_path / "run", tmp_path / "run" / "checkpoints"
    log0 = tmp_path / "run.rank0.log"
    try:
        # checkpoints every 2 steps, keep 2; both ranks SIGKILLed in the 4th save (step 8)
        assert job(run_dir=str(run), steps=8, fault="after_shards:4") == [-9, -9], log0.read_text()[-3000:]
        assert [d.name for d in step_dirs(ck)] == ["step0000004", "step0000006"]  # step 2 pruned
        assert (ck / "latest").read_text().strip() == "step0000006"
        manifest = json.loads((ck / "step0000006" / "manifest.json").read_text())
        assert manifest["kind"] == "sharded" and manifest["world_size"] == 2
        assert {".metadata", "__0_0.distcp", "__1_0.distcp", "meta.pt"} <= set(manifest["files"])
        (tmp,) = [p for p in ck.iterdir() if p.name.startswith(".tmp-step0000008")]
        assert (tmp / "__1_0.distcp").exists() and not (tmp / "manifest.json").exists()
        assert find_resume(ck, clean=False).path == ck / "step0000006"

        original6 = tmp_path / "original6"
        shutil.copytree(ck / "step0000006", original6)
        (ck / "step0000006" / "__1_0.distcp").unlink()  # rank 1's shard of the newest checkpoint lost

        assert job(run_dir=str(run), steps=8) == [0, 0], log0.read_text()[-3000:]
        log = log0.read_text()
        assert "resume: .tmp-step0000008" in log and "incomplete (a save was interrupted); removed" in log
        assert "latest names step0000006, which fails verification" in log
        assert "__1_0.distcp: listed in the manifest but missing" in log
        assert f"resume: from {ck / 'step0000004'} (step 4)" in log
        result = json.loads((run / "result.json").read_text())
        assert result["steps"] == 8
        assert result["unused"] == ["lm_head.weight", "lm_head.bias"] and result["find_unused_parameters"]
        assert (
            "2 trainable parameters get no gradient in a training step (lm_head.weight, lm_head.bias)" in log
        )

        # resumed exactly: step 6 redone from step 4 holds the original step 6's weights and AdamW state
        redone = _full_tensors(ck / "step0000006", tmp_path / "redone.pt")
        orig = _full_tensors(original6, tmp_path / "orig.pt")
        assert sorted(redone) == sorted(orig) and any(k.startswith("optim.") for k in orig)
        for k in orig:
            assert torch.equal(redone[k], orig[k]), k
        # and pruned like the single-file ones: the two newest, no temporary left
        assert [d.name for d in step_dirs(ck)] == ["step0000006", "step0000008"]
        assert (ck / "latest").read_text().strip() == "step0000008"
        assert not [p for p in ck.iterdir() if p.name.startswith(".tmp-")]
        assert find_resume(ck, clean=False).path == ck / "step0000008"
    finally:
        if proc.stdin is not None:
            proc.stdin.close()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
