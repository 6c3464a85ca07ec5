"""2-process gloo runs (CPU) for tests/training/test_sharded_checkpoints.py.

A tiny LightningModule with an LM head that no training step uses (the DDP unused-parameter case
of a VLM backbone without co-training) trains under plug_vla's DDP strategy, with checkpoints
written as torch.distributed.checkpoint shards (DTensors sharded over the two ranks, as FSDP's
``state_dict_type: sharded`` writes them) through plug_vla's AtomicCheckpoint, and
``run.resume=auto``'s ``find_resume``.

``python -m tests.training.sharded_worker`` imports once (Lightning's import is most of a run's
time on a small CI box), then for each JSON line on stdin (``{"run_dir", "steps", "fault"}``) forks
the two ranks, waits for them and prints their exit codes (-9: killed at the fault point) as a JSON
line. Nothing in torch has run in the parent before a fork.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import lightning as L
import torch
import torch.distributed.checkpoint as dcp
from torch import nn
from torch.distributed.device_mesh import init_device_mesh
from torch.distributed.tensor import Replicate, Shard, distribute_tensor
from torch.utils.data import DataLoader, TensorDataset

from plug_vla.training.checkpoint import AtomicCheckpoint, DirCheckpointIO, find_resume
from plug_vla.training.strategies import ddp_strategy_class, make_strategy

META = "meta.pt"


class ShardedDDP(ddp_strategy_class()):  # type: ignore[misc]
    """DDP whose checkpoints are a directory of DCP shards plus rank 0's ``meta.pt``, like
    Lightning's FSDPStrategy with ``state_dict_type="sharded"`` (which needs GPUs)."""

    _state_dict_type = "sharded"

    def _mesh(self) -> Any:
        if not hasattr(self, "_dm"):
            self._dm = init_device_mesh("cpu", (self.world_size,))
        return self._dm

    def _shard(self, t: torch.Tensor) -> Any:
        return distribute_tensor(t.detach().clone(), self._mesh(), [Shard(0)] if t.dim() else [Replicate()])

    def save_checkpoint(self, checkpoint: dict[str, Any], filepath: Any, storage_options: Any = None) -> None:
        path = Path(self.broadcast(filepath))
        path.mkdir(parents=True, exist_ok=True)
        state = {"model": {k: self._shard(v) for k, v in checkpoint.pop("state_dict").items()}, "optim": {}}
        for i, sd in enumerate(checkpoint.pop("optimizer_states")):
            for idx, st in sd["state"].items():
                for k, v in st.items():
                    state["optim"][f"{i}/{idx}/{k}"] = self._shard(v)
            checkpoint[f"param_groups_{i}"] = sd["param_groups"]
            checkpoint[f"n_states_{i}"] = len(sd["state"])
        dcp.save(state, checkpoint_id=path)
        if self.global_rank == 0:
            torch.save(checkpoint, path / META)

    def load_checkpoint(self, checkpoint_path: Any, weights_only: bool | None = None) -> dict[str, Any]:
        path = Path(self.broadcast(checkpoint_path))
        ckpt = torch.load(path / META, weights_only=True)
        md = dcp.FileSystemReader(path).read_metadata().state_dict_metadata
        flat = {
            k: torch.empty(tuple(m.size), dtype=m.properties.dtype)
            for k, m in md.items()
            if hasattr(m, "size")
        }
        nested: dict[str, dict[str, torch.Tensor]] = {"model": {}, "optim": {}}
        for k, v in flat.items():
            top, rest = k.split(".", 1)
            nested[top][rest] = v
        dcp.load(nested, checkpoint_id=path)  # every rank reads the full tensors from both shards
        ckpt["state_dict"] = nested["model"]
        opts = []
        i = 0
        while f"param_groups_{i}" in ckpt:
            st: dict[int, dict[str, torch.Tensor]] = {}
            for k, v in nested["optim"].items():
                oi, idx, name = k.split("/")
                if int(oi) == i:
                    st.setdefault(int(idx), {})[name] = v
            opts.append({"state": st, "param_groups": ckpt.pop(f"param_groups_{i}")})
            ckpt.pop(f"n_states_{i}")
            i += 1
        ckpt["optimizer_states"] = opts
        return ckpt


class Tiny(L.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.body = nn.Linear(4, 8)
        self.out = nn.Linear(8, 2)
        self.lm_head = nn.Linear(8, 6)  # never used by training_step: no gradient, ever

    def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
        x, y = batch
        loss = nn.functional.mse_loss(self.out(torch.tanh(self.body(x))), y)
        self.log("train/loss", loss)
        return loss

    def configure_optimizers(self) -> Any:
        return torch.optim.AdamW(self.parameters(), lr=0.05)

    def train_dataloader(self) -> DataLoader:
        g = torch.Generator().manual_seed(1)
        x = torch.randn(16, 4, generator=g)
        return DataLoader(TensorDataset(x, x[:, :2] * 2 - x[:, 2:]), batch_size=4)  # 2 batches/epoch/rank


def run(run_dir: Path, max_steps: int) -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(1)
    L.seed_everything(0, verbose=False)
    base = make_strategy({"name": "ddp", "process_group_backend": "gloo"})
    strategy = ShardedDDP(process_group_backend="gloo", find_unused=base.find_unused)
    assert not DirCheckpointIO.fits(strategy)
    ckpt_dir = run_dir / "checkpoints"
    trainer = L.Trainer(
        accelerator="cpu",
        devices=2,
        strategy=strategy,
        max_steps=max_steps,
        callbacks=[AtomicCheckpoint(ckpt_dir, every_n_steps=2, keep=2)],
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    point = find_resume(ckpt_dir, clean=trainer.is_global_zero)  # run.resume=auto
    point.report()
    model = Tiny()
    trainer.fit(model, ckpt_path=str(point.path) if point.path else None)
    if trainer.is_global_zero:
        (run_dir / "result.json").write_text(
            json.dumps(
                {
                    "steps": trainer.global_step,
                    "unused": strategy.unused,
                    "find_unused_parameters": strategy._ddp_kwargs.get("find_unused_parameters"),
                }
            )
        )


def _rank(r: int, port: int, job: dict[str, Any]) -> int:
    pid = os.fork()
    if pid:
        return pid
    code = 1
    try:
        os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), LOCAL_RANK=str(r), NODE_RANK="0")
        os.environ.update(WORLD_SIZE="2", PLUG_VLA_FAULT_AT=job.get("fault") or "")
        log = os.open(f"{job['run_dir']}.rank{r}.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND)
        os.dup2(log, 1)
        os.dup2(log, 2)
        run(Path(job["run_dir"]), int(job["steps"]))
        code = 0
    except BaseException:
        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def main() -> None:
    for line in sys.stdin:
        job = json.loads(line)
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        pids = [_rank(r, port, job) for r in (0, 1)]
        codes: dict[int, int] = {}
        deadline = time.monotonic() + float(job.get("timeout", 120))
        first = float("inf")  # when the first rank ended: the other gets 20 s more
        while len(codes) < 2:
            for pid in pids:
                if pid not in codes and (done := os.waitpid(pid, os.WNOHANG))[0]:
                    codes[pid] = os.waitstatus_to_exitcode(done[1])
            if time.monotonic() > deadline or time.monotonic() > first + 20:
                for pid in pids:
                    if pid not in codes:
                        os.kill(pid, 9)
                        codes[pid] = os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])
            if codes and first == float("inf"):
                first = time.monotonic()
            time.sleep(0.05)
        print(json.dumps({"exit": [codes[p] for p in pids]}), flush=True)


if __name__ == "__main__":
    main()
