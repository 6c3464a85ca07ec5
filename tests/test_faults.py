"""Faults injected for real: a training subprocess (the real CLI) SIGKILLed at every named point of a
checkpoint save and mid-epoch, then resumed; corrupt checkpoint files; a NaN in a batch; bad stats.

One uninterrupted reference run is shared by every case. Every run logs one JSON line per step
(loss, learning rates, the episode and frame ids of every sample: ``trainer.step_log=batches``);
a resumed run must reproduce the reference's file line for line and end with bit-identical weights.

Layout of the runs (6 batches of 4 per epoch, a checkpoint every 4 steps, 14 steps):
checkpoints at 4 (epoch 0, mid-epoch), 8 (epoch 1, mid-epoch), 12 (the end of epoch 1) and 14.
A NaN goes into the batch of step 6 in every run (``optim.nonfinite=skip``), so every resume from
step 4 also has to reproduce the skipped step.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from plug_vla.core.io import FAULT_POINTS, IntegrityError, verify_manifest
from plug_vla.training.checkpoint import (
    LATEST,
    DirCheckpointIO,
    NonFiniteWeightsError,
    find_resume,
    load_checkpoint,
)
from tests import forked_cli
from tests.conftest import REPO

NAN_STEP = 6
STEPS = 14
ARGS = [
    "backbone.preset=tiny",
    "head.hidden=64",
    "head.n_layers=1",
    "data.batch_size=4",
    "++data.samples_per_epoch=24",
    f"trainer.max_steps={STEPS}",
    "trainer.checkpoint_every_n_steps=4",
    "trainer.keep_checkpoints=-1",
    "trainer.step_log=batches",
    "trainer.log_every_n_steps=1",
    "trainer.enable_progress_bar=false",
    "run.threads=1",
]


def train(
    ds: Path, run: Path, *extra: str, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    e = {k: v for k, v in os.environ.items() if not k.startswith("PLUG_VLA_FAULT")}
    e.update({"PLUG_VLA_FAULT_NAN_AT": str(NAN_STEP), **(env or {})})
    args = [
        "train",
        "demo/pick",
        f"++data.datasets=[{{root: '{ds}', repo_id: local/demo_pick}}]",
        f"++run.dir='{run}'",
        *ARGS,
        *extra,
    ]
    if forked_cli.enabled():  # its own process all the same: the SIGKILL ends it, not the test
        return forked_cli.run(args, e, REPO, 1200)
    cmd = [sys.executable, "-m", "plug_vla.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env=e, cwd=REPO, timeout=1200)


def steps(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "steps.jsonl").read_text().splitlines()]


def latest(run: Path) -> str:
    return (run / "checkpoints" / LATEST).read_text().strip()


def weights(path: Path) -> dict[str, torch.Tensor]:
    return load_file(str(path / "model.safetensors"))


def assert_same_weights(a: Path, b: Path) -> None:
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    diff = [k for k in wa if not torch.equal(wa[k], wb[k])]
    assert not diff, f"{len(diff)} tensors differ, e.g. {diff[:3]}"


@pytest.fixture(scope="module")
def reference(tiny_demo_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    run = tmp_path_factory.mktemp("faults_reference") / "run"
    r = train(tiny_demo_dataset, run)
    assert r.returncode == 0, r.stderr[-4000:]
    return run, r.stderr


def test_reference_run_and_the_skipped_nan_step(reference: tuple[Path, str]) -> None:
    run, stderr = reference
    log = steps(run)
    assert [s["step"] for s in log] == list(range(1, STEPS + 1))
    assert [s["epoch"] for s in log] == [0] * 6 + [1] * 6 + [2] * 2
    assert all(len(s["episodes"]) == len(s["frames"]) == 4 for s in log)
    # the NaN batch: skipped, logged with its step and the batch's episode ids, training went on
    bad = log[NAN_STEP - 1]
    assert bad["skipped"] and bad["loss"] is None
    assert all(not s["skipped"] and np.isfinite(s["loss"]) for s in log if s["step"] != NAN_STEP)
    assert f"non-finite loss at step {NAN_STEP} (episodes {sorted(set(bad['episodes']))}): skip" in stderr
    ckpts = run / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == [
        LATEST,
        "step0000004",
        "step0000008",
        "step0000012",
        "step0000014",
    ]
    assert latest(run) == "step0000014"
    for d in ckpts.glob("step*"):
        verify_manifest(d)
        assert all(torch.isfinite(t).all() for t in weights(d).values())
    assert load_checkpoint(ckpts / "step0000012")["global_step"] == 12
    assert_same_weights(ckpts / "step0000014", run / "policy")


# (fault, what the kill leaves, the step resumed from)
KILLS = [(f"{p}:2", p, 4) for p in FAULT_POINTS] + [("after_step:10", "mid_epoch", 8)]


@pytest.mark.parametrize(("fault", "case", "resumed_from"), KILLS, ids=[k[1] for k in KILLS])
def test_sigkill_then_resume_matches_the_uninterrupted_run(
    fault: str,
    case: str,
    resumed_from: int,
    reference: tuple[Path, str],
    tiny_demo_dataset: Path,
    tmp_path: Path,
) -> None:
    ref, _ = reference
    run = tmp_path / "run"
    r = train(tiny_demo_dataset, run, env={"PLUG_VLA_FAULT_AT": fault})
    assert r.returncode == -9, f"not killed ({r.returncode}): {r.stderr[-3000:]}"
    ckpts = run / "checkpoints"
    # what the crash left: the previous checkpoint committed and loadable, the new one not committed
    assert latest(run) == f"step{resumed_from:07d}"
    prev = load_checkpoint(ckpts / latest(run))
    assert prev["global_step"] == resumed_from
    tmps = [p.name for p in ckpts.iterdir() if p.name.startswith(".tmp-step0000008")]
    if case in ("after_write", "after_fsync", "before_rename"):
        assert tmps and not (ckpts / "step0000008").exists()
    elif case in ("after_rename", "before_latest"):
        assert not tmps
        verify_manifest(ckpts / "step0000008")  # complete, but `latest` never moved to it
    else:
        assert not tmps and not (ckpts / "step0000012").exists()
        assert [s["step"] for s in steps(run)] == list(range(1, 11))  # killed after step 10, mid-epoch 1

    r = train(tiny_demo_dataset, run, "run.resume=auto")
    assert r.returncode == 0, r.stderr[-4000:]
    assert f"resume: from {ckpts / f'step{resumed_from:07d}'}" in r.stderr
    if case in ("after_write", "after_fsync", "before_rename"):
        assert re.search(
            r"resume: \.tmp-step0000008\S*: incomplete \(a save was interrupted\); removed", r.stderr
        )
    if case in ("after_rename", "before_latest"):
        assert "resume: step0000008: newer than step0000004 but never committed" in r.stderr
    assert not [p for p in ckpts.iterdir() if p.name.startswith(".tmp-")]
    # batch for batch: the same samples, losses, learning rates, skipped step; then the same weights
    assert steps(run) == steps(ref)
    assert latest(run) == "step0000014"
    assert_same_weights(ckpts / "step0000014", ref / "checkpoints" / "step0000014")
    assert_same_weights(run / "policy", ref / "policy")


def test_corrupt_latest_falls_back_to_the_previous_checkpoint(
    reference: tuple[Path, str], tiny_demo_dataset: Path, tmp_path: Path
) -> None:
    """A truncated weight file in the checkpoint `latest` names: reported, and the run resumes from the
    one before (step 12, the end of an epoch) and still matches."""
    ref, _ = reference
    run = tmp_path / "run"
    shutil.copytree(ref, run)
    w = run / "checkpoints" / "step0000014" / "model.safetensors"
    w.write_bytes(w.read_bytes()[:-64])
    r = train(tiny_demo_dataset, run, "run.resume=auto")
    assert r.returncode == 0, r.stderr[-4000:]
    assert (
        "latest names step0000014, which fails verification" in r.stderr and "model.safetensors" in r.stderr
    )
    assert f"resume: from {run / 'checkpoints' / 'step0000012'}" in r.stderr
    assert steps(run) == steps(ref)
    assert_same_weights(run / "checkpoints" / "step0000014", ref / "checkpoints" / "step0000014")


def test_resume_with_another_batch_size_warns_and_keeps_the_sample_position(
    reference: tuple[Path, str], tiny_demo_dataset: Path, tmp_path: Path
) -> None:
    ref, _ = reference
    run = tmp_path / "run"
    r = train(
        tiny_demo_dataset,
        run,
        f"run.resume='{ref / 'checkpoints' / 'step0000008'}'",
        "data.batch_size=2",
        "trainer.max_steps=10",
    )
    assert r.returncode == 0, r.stderr[-4000:]
    assert "resuming with batch size 4 -> 2 since the checkpoint" in r.stderr
    assert "8 samples into epoch 1" in r.stderr and "no longer matches an uninterrupted one" in r.stderr
    new, old = steps(run), steps(ref)
    assert [s["step"] for s in new] == [9, 10]
    # the reference's step 9 is samples 8..11 of epoch 1: the two halves are the new steps 9 and 10
    assert new[0]["episodes"] + new[1]["episodes"] == old[8]["episodes"]
    assert new[0]["frames"] + new[1]["frames"] == old[8]["frames"]


def test_nan_with_stop_ends_the_run_and_writes_no_checkpoint_after_it(
    tiny_demo_dataset: Path, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    r = train(tiny_demo_dataset, run, "optim.nonfinite=stop")
    assert r.returncode != 0
    m = re.search(rf"non-finite loss nan at step {NAN_STEP}, episodes \[([\d, ]+)\]", r.stderr)
    assert m, r.stderr[-3000:]
    log = steps(run)
    assert [s["step"] for s in log] == list(range(1, NAN_STEP))  # step 6 never completed
    assert latest(run) == "step0000004"
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [LATEST, "step0000004"]
    assert not (run / "policy").exists()


# -- in-process: checkpoint files, non-finite weights, stats, unpickling ---------------------------
def test_truncated_and_flipped_checkpoint_files_are_named(
    reference: tuple[Path, str], tmp_path: Path
) -> None:
    ref, _ = reference
    ck = tmp_path / "step0000008"
    shutil.copytree(ref / "checkpoints" / "step0000008", ck)
    w = ck / "model.safetensors"
    good = w.read_bytes()
    w.write_bytes(good[: len(good) // 2])
    with pytest.raises(IntegrityError, match=r"model\.safetensors.*truncated"):
        load_checkpoint(ck)
    w.write_bytes(good)
    s = ck / "trainer_state.pt"
    data = bytearray(s.read_bytes())
    data[len(data) // 3] ^= 0x01
    s.write_bytes(bytes(data))
    with pytest.raises(IntegrityError, match=r"trainer_state\.pt.*sha256"):
        load_checkpoint(ck)
    # find_resume never picks it: with no good checkpoint there is nothing to resume from
    (tmp_path / LATEST).write_text("step0000008\n")
    point = find_resume(tmp_path)
    assert point.path is None and any("trainer_state.pt" in line for line in point.ignored)


def test_nonfinite_weights_are_never_written(tmp_path: Path) -> None:
    state = {"a": torch.ones(3), "b": torch.tensor([1.0, float("inf")])}
    with pytest.raises(NonFiniteWeightsError, match=r"non-finite weights in \['b'\]"):
        DirCheckpointIO().save_checkpoint({"state_dict": state, "global_step": 3}, tmp_path / "step0000003")
    assert list(tmp_path.iterdir()) == []  # neither the checkpoint nor a temporary directory


@pytest.mark.parametrize(("bad", "match"), [("nan", "contain NaN or Inf"), ("zero", "zero variance")])
def test_bad_stats_rejected_when_the_policy_is_built(tiny_policy_dir: Path, bad: str, match: str) -> None:
    from plug_vla.compose.build import build_policy
    from plug_vla.embodiments.transforms import StatsError

    cfg = json.loads((tiny_policy_dir / "config.json").read_text())["recipe"]
    stats = json.loads((tiny_policy_dir / "stats.json").read_text())
    key = next(k for k in stats if k.startswith("state:"))
    stats[key]["std"][1] = float("nan") if bad == "nan" else 0.0
    with pytest.raises(StatsError, match=match):
        build_policy(cfg, stats=stats)


def test_torch_load_only_with_weights_only() -> None:
    """Nothing is unpickled: every torch.load in the package passes weights_only=True."""
    calls = []
    for f in (REPO / "plug_vla").rglob("*.py"):
        for m in re.finditer(r"torch\.load\(([^()]*(?:\([^()]*\)[^()]*)*)\)", f.read_text()):
            calls.append((f.relative_to(REPO), m.group(1)))
    assert calls, "expected the checkpoint loader's torch.load"
    assert [c for c in calls if "weights_only=True" not in c[1]] == []


def test_resume_with_weight_ema_matches_the_uninterrupted_run(
    tiny_demo_dataset: Path, tmp_path: Path
) -> None:
    """With ``trainer.ema_decay`` a checkpoint holds the average (what the policy ships) and the live
    weights beside it; resuming from step 8 must carry both on: the same steps, the same average."""
    ema = ["++trainer.ema_decay=0.5", "++trainer.ema_start_step=1"]
    ref = tmp_path / "ref"
    r = train(tiny_demo_dataset, ref, *ema)
    assert r.returncode == 0, r.stderr[-4000:]
    run = tmp_path / "run"
    shutil.copytree(ref, run)
    ckpts = run / "checkpoints"
    for later in ("step0000012", "step0000014"):
        shutil.rmtree(ckpts / later)
    shutil.rmtree(run / "policy")
    (ckpts / LATEST).write_text("step0000008\n")
    r = train(tiny_demo_dataset, run, *ema, "run.resume=auto")
    assert r.returncode == 0, r.stderr[-4000:]
    assert f"resume: from {ckpts / 'step0000008'}" in r.stderr
    assert steps(run) == steps(ref)
    assert_same_weights(ckpts / "step0000014", ref / "checkpoints" / "step0000014")
    assert_same_weights(run / "policy", ref / "policy")
    # and the average is not the live weights (else this test could not tell them apart)
    live = load_checkpoint(ref / "checkpoints" / "step0000014")["current_model_state"]
    avg = weights(ref / "policy")
    assert any(not torch.equal(live[k].cpu(), avg[k]) for k in avg if k in live)
