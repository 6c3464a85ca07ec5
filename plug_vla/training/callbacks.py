"""SimEvalCallback: closed-loop rollouts during training, logged through Lightning's logger.

Runs on rank 0 only (other ranks wait at a barrier), never during the sanity check, and keeps the
steps it has evaluated in its state so a resumed run neither repeats nor skips an evaluation:
on resume it catches up any due step that the checkpoint did not see evaluated.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np

from plug_vla.evaluation.evaluate import Job, run_jobs, success_table

log = logging.getLogger(__name__)


class SimEvalCallback(L.Callback):
    def __init__(
        self,
        every_n_train_steps: int,
        episodes: int,
        sim: dict[str, Any],
        seed_offset: int = 1_000_000,
        out_dir: str | Path | None = None,
        replan_every: int | None = None,
        video: bool = True,
        chunking: Any = None,
    ) -> None:
        if every_n_train_steps <= 0:
            raise ValueError("every_n_train_steps must be positive")
        self.every = int(every_n_train_steps)
        self.episodes = int(episodes)
        self.sim = dict(sim)
        self.seed_offset = seed_offset
        self.out_dir = Path(out_dir) if out_dir else None
        self.replan_every = replan_every
        self.video = video
        # a plug_vla.heads.chunking.ChunkExecution (replan_every fills its `execute` where it names
        # none); None: replanning every replan_every actions
        self.chunking = chunking
        self.done_steps: list[int] = []
        self.history: list[dict[str, Any]] = []
        self.waits: list[dict[str, Any]] = []  # ranks > 0: each evaluation they waited for (not saved)

    # -- state survives resume --------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"done_steps": list(self.done_steps), "history": list(self.history), "every": self.every}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.done_steps = [int(s) for s in state_dict.get("done_steps", [])]
        self.history = list(state_dict.get("history", []))

    # -- hooks --------------------------------------------------------------------------------------
    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # A checkpoint written at a due step before this callback ran there: evaluate it now.
        step = trainer.global_step
        if step > 0 and step % self.every == 0 and step not in self.done_steps:
            self._evaluate(trainer, pl_module, step)

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        if trainer.sanity_checking:
            return
        step = trainer.global_step
        if step > 0 and step % self.every == 0 and step not in self.done_steps:
            self._evaluate(trainer, pl_module, step)

    def _evaluate(self, trainer: L.Trainer, pl_module: L.LightningModule, step: int) -> None:
        if trainer.is_global_zero:
            out = self.out_dir or Path(trainer.default_root_dir) / "eval"
            out.mkdir(parents=True, exist_ok=True)
            jobs = [
                Job(
                    seed=self.seed_offset + i,
                    task=None,
                    actor="policy",
                    video=str(out / f"step{step:07d}.mp4") if (self.video and i == 0) else None,
                )
                for i in range(self.episodes)
            ]
            was_training = pl_module.training
            pl_module.eval()
            try:
                recs = run_jobs(
                    jobs,
                    self.sim,
                    policy=pl_module,
                    workers=0,
                    replan_every=self.replan_every,
                    chunking=None
                    if self.chunking is None
                    else self.chunking.with_default_execute(self.replan_every),
                    desc=f"sim eval @ {step}",
                    show_progress=False,
                )
            finally:
                pl_module.train(was_training)
            table = success_table(recs)["policy"]
            rate = float(table["success"])
            row = {
                "step": step,
                "success_rate": rate,
                "episodes": len(recs),
                "mean_steps": float(np.mean([r.steps for r in recs])),
                "rank": trainer.global_rank,
            }
            self.history.append(row)
            (out / f"step{step:07d}.json").write_text(json.dumps({"row": row, "table": table}, indent=1))
            for logger in trainer.loggers:
                logger.log_metrics({"eval/success_rate": rate, "eval/episodes": float(len(recs))}, step=step)
                self._log_video(logger, out / f"step{step:07d}.mp4", step)
            log.info("sim eval at step %d: success %.1f%% over %d episodes", step, 100 * rate, len(recs))
        self.done_steps.append(step)
        if trainer.world_size > 1:
            t0 = time.perf_counter()
            trainer.strategy.barrier("sim_eval")
            if not trainer.is_global_zero:
                waited = time.perf_counter() - t0
                self.waits.append({"step": step, "rank": trainer.global_rank, "waited_s": round(waited, 3)})
                log.info(
                    "rank %d waited %.1f s for the sim eval at step %d", trainer.global_rank, waited, step
                )

    @staticmethod
    def _log_video(logger: Any, path: Path, step: int) -> None:
        if not path.exists():
            return
        try:
            from lightning.pytorch.loggers import WandbLogger
        except ImportError:  # pragma: no cover
            return
        if isinstance(logger, WandbLogger):
            import wandb

            logger.experiment.log(
                {"eval/video": wandb.Video(str(path), format="mp4"), "trainer/global_step": step}
            )


def _step_of(line: str) -> float:
    try:
        return float(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):
        return float("inf")


class StepLog(L.Callback):
    """One JSON line per training batch in ``<run>/steps.jsonl``: step, loss, learning rates, and with
    ``batches`` the episode and frame ids of every sample.

    It is the record exact resume is checked against. On resume the lines after the checkpoint's
    step are dropped (those steps are redone), so the file always reads as one uninterrupted run.
    """

    def __init__(self, path: str | Path, batches: bool = False) -> None:
        self.path = Path(path)
        self.batches = batches
        self._pending: dict[str, Any] = {}

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        step = trainer.global_step
        if self.path.exists():
            lines = self.path.read_text().splitlines()
            kept = [ln for ln in lines if _step_of(ln) <= step]  # a line cut by a crash reads as step inf
            if len(kept) != len(lines):
                log.info(
                    "step log: %d lines after step %d dropped (redone after resume)",
                    len(lines) - len(kept),
                    step,
                )
            from plug_vla.core.io import atomic_write_text

            atomic_write_text(self.path, "".join(ln + "\n" for ln in kept))

    def on_train_batch_start(
        self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int
    ) -> None:
        from plug_vla.core.contracts import split_cotrain_batch

        vla, _ = split_cotrain_batch(batch)
        rec: dict[str, Any] = {"lr": [float(g["lr"]) for g in trainer.optimizers[0].param_groups]}
        if self.batches:
            for key, name in (
                ("episode_index", "episodes"),
                ("frame_index", "frames"),
                ("dataset_index", "datasets"),
            ):
                if key in vla:
                    rec[name] = [int(x) for x in vla[key].reshape(-1).tolist()]
        self._pending = rec

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        if not trainer.is_global_zero:
            return
        loss = outputs.get("loss") if isinstance(outputs, dict) else outputs
        rec = {
            "step": int(trainer.global_step),
            "epoch": int(trainer.current_epoch),
            "batch": int(batch_idx),
            "loss": None if loss is None else float(loss.detach()),
            **self._pending,
        }
        rec["skipped"] = loss is None  # a non-finite loss with optim.nonfinite=skip
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")
