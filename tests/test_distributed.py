"""Lightning strategies from recipe groups, and a real 2-process DDP run (gloo, CPU) through the CLI.

The DDP run has SimEvalCallback on at every step: rank 0 alone rolls out episodes and writes eval
rows while rank 1 waits at the barrier, and the whole run must finish inside a bounded time (a
deadlock would hit the timeout, and the strategy's own process-group timeout backs that up).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from plug_vla.compose.recipes import compose_recipe, resolve
from plug_vla.core.config import ConfigError
from plug_vla.training.strategies import check_wrapped, make_strategy, strategy_kwargs
from tests.conftest import REPO, run_cli

FAST = [
    "backbone.preset=tiny",
    "head.hidden=64",
    "head.n_layers=1",
    "data.batch_size=8",
    "data.cache_decoded=false",
    "sim.max_steps=15",
    "eval.episodes=1",
    "eval.video=false",
    "trainer.enable_progress_bar=false",
    "trainer.log_every_n_steps=1",
    "run.threads=1",
]


@pytest.mark.parametrize(
    ("group", "cls", "expect"),
    [
        ("cpu_ddp", "DDPStrategy", {"_process_group_backend": "gloo"}),
        ("ddp", "DDPStrategy", {}),
        ("fsdp", "FSDPStrategy", {"_state_dict_type": "sharded"}),
        ("h100x8", "FSDPStrategy", {"_state_dict_type": "sharded"}),
    ],
)
def test_strategy_groups_build_lightning_strategies(group: str, cls: str, expect: dict) -> None:
    cfg = resolve(compose_recipe("demo/pick", [f"trainer={group}"]))
    strategy = make_strategy(cfg["trainer"]["strategy"])
    assert cls in [c.__name__ for c in type(strategy).__mro__]
    for attr, value in expect.items():
        assert getattr(strategy, attr) == value
    if group == "h100x8":  # FSDP's ZeRO-2 (StarVLA launches DeepSpeed ZeRO-2) on 8 devices
        from torch.distributed.fsdp import ShardingStrategy

        assert strategy.sharding_strategy == ShardingStrategy.SHARD_GRAD_OP
        assert cfg["trainer"]["devices"] == 8 and cfg["trainer"]["precision"] == "bf16-mixed"


def test_er15_wraps_qwen3_vl_layers_and_refuses_a_foreign_backbone() -> None:
    from transformers.models.qwen3_vl.modeling_qwen3_vl import Qwen3VLTextDecoderLayer, Qwen3VLVisionBlock

    cfg = resolve(compose_recipe("libero/er15_oft"))
    name, kw = strategy_kwargs(cfg["trainer"]["strategy"])
    assert name == "fsdp" and kw["auto_wrap_policy"] == {Qwen3VLTextDecoderLayer, Qwen3VLVisionBlock}
    from torch import nn

    with pytest.raises(ConfigError, match="no Qwen3VLTextDecoderLayer"):
        check_wrapped(cfg["trainer"]["strategy"], nn.Sequential(nn.Linear(2, 2)))
    with pytest.raises(ConfigError, match="cannot import"):
        strategy_kwargs({"name": "fsdp", "auto_wrap": ["transformers.NoSuchLayer"]})
    with pytest.raises(ConfigError, match="Did you mean 'ddp'"):
        strategy_kwargs({"name": "dpp"})


def _run_group(args: list[str], timeout: float) -> tuple[int, str]:
    """The CLI in its own process group: on timeout every rank it launched is killed with it."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "plug_vla.cli", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        pytest.fail(f"DDP run still going after {timeout} s (deadlock?):\n{out[-3000:]}")
    return proc.returncode, out


def test_ddp_two_processes_with_sim_eval_on_rank_zero_only(tiny_demo_dataset: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    # Two bounds on a deadlock: cpu_ddp's process-group timeout (600 s) fails a rank stuck at the
    # eval barrier, and the whole group is killed past 1500 s (generous: a shared 2-core CI box).
    rc, out = _run_group(
        [
            "train",
            "demo/pick",
            "trainer=cpu_ddp",
            "trainer.max_steps=2",
            "eval.every_n_steps=1",
            f"++data.datasets=[{{root: '{tiny_demo_dataset}', repo_id: local/demo_pick}}]",
            f"++run.dir='{run}'",
            *FAST,
        ],
        timeout=1500,
    )
    assert rc == 0, out[-4000:]
    rank0 = json.loads((run / "result.json").read_text())
    rank1 = json.loads((run / "result.rank1.json").read_text())
    assert rank0["world_size"] == rank1["world_size"] == 2
    assert (rank0["rank"], rank1["rank"]) == (0, 1)
    assert rank0["steps"] == rank1["steps"] == 2
    # rank 0 evaluated at steps 1 and 2; rank 1 rolled out nothing and waited at both evaluations
    assert [row["step"] for row in rank0["sim_eval"]["rows"]] == [1, 2]
    assert all(row["rank"] == 0 and row["episodes"] == 1 for row in rank0["sim_eval"]["rows"])
    assert rank1["sim_eval"]["rows"] == []
    assert [w["step"] for w in rank1["sim_eval"]["waits"]] == [1, 2]
    assert rank0["sim_eval"]["waits"] == []
    with open(run / "logs" / "metrics.csv") as f:  # one eval row per step in the (rank-0) log
        steps = [int(row["step"]) for row in csv.DictReader(f) if row.get("eval/success_rate")]
    assert steps == [1, 2]
    assert sorted(p.name for p in (run / "eval").glob("*.json")) == ["step0000001.json", "step0000002.json"]
    assert (run / "policy" / "model.safetensors").exists()


def test_fsdp_on_cpu_is_refused_before_any_work(tmp_path: Path) -> None:
    r = run_cli(
        "train",
        "demo/pick",
        "trainer=cpu_ddp",
        "trainer.strategy.name=fsdp",
        f"++run.dir='{tmp_path / 'run'}'",
    )
    assert r.returncode == 2, r.stderr[-2000:]
    assert "GPUs only" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "run").exists()
