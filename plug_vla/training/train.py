"""``plug-vla train``: preflight, then Lightning training into a run directory.

Preflight (recipe, components, every config key, dataset keys and shapes) runs before the run
directory exists, so a bad input leaves nothing behind. The run directory holds the resolved
config, CSV (and optionally wandb) logs, Lightning checkpoints, eval videos and the final policy
directory.
"""

from __future__ import annotations

import json
import logging
import os
import shlex
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import lightning as L

from plug_vla.accel.config import AccelConfig, accel_config, train_note
from plug_vla.core.config import ConfigError, bind
from plug_vla.data.datamodule import DataConfig
from plug_vla.heads.chunking import ChunkExecution
from plug_vla.training.init import InitConfig, InitSource
from plug_vla.training.strategies import check_wrapped

log = logging.getLogger(__name__)


@dataclass
class TrainerConfig:
    """The subset of ``lightning.Trainer`` arguments recipes set; passed through unchanged."""

    max_steps: int = 1000
    max_epochs: int | None = None
    accelerator: str = "auto"
    devices: Any = "auto"
    strategy: Any = "auto"
    num_nodes: int = 1
    precision: str = "32-true"
    accumulate_grad_batches: int = 1
    gradient_clip_val: float | None = 1.0
    log_every_n_steps: int = 10
    val_check_interval: Any = None
    check_val_every_n_epoch: int | None = None
    enable_progress_bar: bool = True
    deterministic: bool = False
    # exponential moving average of the weights (Lightning's EMAWeightAveraging; not a Trainer argument):
    # the saved policy holds the average, which smooths the closed-loop outcome of the last steps' noise
    ema_decay: float | None = None
    ema_start_step: int = 0
    checkpoint_every_n_steps: int = 0  # 0 = only at the end
    keep_checkpoints: int = 2  # newest complete checkpoints kept (-1: all)
    # <run>/steps.jsonl, one line per batch: "metrics" (step, loss, lr), "batches" (+ episode and frame
    # ids of every sample: what exact-resume tests compare), "off"
    step_log: Literal["off", "metrics", "batches"] = "metrics"
    logger: Literal["csv", "wandb", "csv+wandb"] = "csv"
    wandb_mode: Literal["offline", "online", "disabled"] = "offline"
    wandb_project: str = "plug_vla"
    # Lightning's DeviceStatsMonitor in the callbacks (GPU memory per step: torch.cuda.memory_stats, e.g.
    # allocated_bytes.all.peak; on the CPU psutil's memory / CPU percentages): "auto" = on when
    # training on CUDA. Logged to the run's loggers (<run>/logs/metrics.csv) every log_every_n_steps.
    device_stats: bool | Literal["auto"] = "auto"


@dataclass
class EvalConfig:
    every_n_steps: int = 0  # 0 disables SimEvalCallback
    episodes: int = 10
    replan_every: int | None = None
    # how chunks are executed (replan / ensemble / rtc): plug_vla.heads.chunking.ChunkExecution;
    # `plug-vla eval` and the demo read it from the policy's recipe as well
    chunking: ChunkExecution = field(default_factory=ChunkExecution)
    video: bool = True
    seed_offset: int = 1_000_000


@dataclass
class RunConfig:
    dir: str | None = None
    root: str = "runs"
    seed: int = 0
    resume: str | None = None  # a checkpoint directory, or "auto" (the one checkpoints/latest names)
    threads: int | None = None


def _section(cfg: dict[str, Any], key: str, cls: type) -> Any:
    return bind(cls, cfg.get(key) or {}, where=key)


@dataclass
class Prepared:
    cfg: dict[str, Any]
    data: DataConfig
    trainer: TrainerConfig
    eval: EvalConfig
    run: RunConfig
    datamodule: Any
    policy: Any
    strategy: Any = "auto"
    init: InitSource | None = None  # the policy directory the run starts from (``init.policy``)


SECTIONS: dict[str, type] = {
    "data": DataConfig,
    "trainer": TrainerConfig,
    "eval": EvalConfig,
    "run": RunConfig,
    "init": InitConfig,
    "accel": AccelConfig,  # read by serve / eval / predict from the saved recipe; train validates it
}
WEIGHT_KEYS = ("pretrained", "tokenizer")  # component keys that name a local model folder


def _fetch_hint(fetch: str | None, path: Path, default: str) -> str:
    return f"Fetch it: {fetch.replace('{path}', str(path))}" if fetch else default


def missing_inputs(cfg: dict[str, Any], data: DataConfig) -> list[str]:
    """Every dataset, VLM file and pretrained folder the recipe names that is not on disk, each with
    what to fetch and where to put it (the recipe's ``fetch`` hints)."""
    out = []
    for kind in ("backbone", "head"):
        node = cfg.get(kind) or {}
        for key in WEIGHT_KEYS:
            if not node.get(key):
                continue
            path = Path(str(node[key]))
            if not (path / "config.json").is_file() and not (key == "tokenizer" and path.is_dir()):
                hint = _fetch_hint(
                    node.get("fetch") if key == "pretrained" else None,
                    path,
                    f"download the model into that folder, or point {kind}.{key} at a local copy",
                )
                out.append(
                    f"{kind}.{key}: no Hugging Face model folder at {path} (config.json missing). {hint}"
                )
    for i, spec in enumerate(data.datasets):
        root = Path(spec.root)
        if not (root / "meta" / "info.json").exists():
            hint = _fetch_hint(
                spec.fetch,
                root,
                "Record one with `plug-vla demo` / plug_vla.data.record, or convert/download it there.",
            )
            out.append(
                f"data.datasets[{i}] ({spec.repo_id}): no LeRobot dataset at {root} (meta/info.json "
                f"missing). {hint}"
            )
    if data.vlm is not None and data.vlm.path is not None and not Path(data.vlm.path).is_file():
        path = Path(data.vlm.path)
        out.append(
            f"data.vlm.path: no VLM co-training file at {path}. "
            + _fetch_hint(data.vlm.fetch, path, "Write one (JSONL or LLaVA JSON, see VLMCotrainConfig).")
        )
    return out


def check_inputs(cfg: dict[str, Any], data: DataConfig) -> None:
    missing = missing_inputs(cfg, data)
    if len(missing) == 1:
        raise FileNotFoundError(missing[0])
    if missing:
        raise FileNotFoundError(
            f"{len(missing)} inputs of the recipe are missing:\n  " + "\n  ".join(missing)
        )


def preflight(data: DataConfig, embodiment: Any) -> None:
    """Dataset keys and shapes against the embodiment's declaration, from metadata only (no decoding)."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    from plug_vla.core.contracts import ContractError

    for spec in data.datasets:
        root = Path(spec.root)
        meta = LeRobotDatasetMetadata(spec.repo_id, root=str(root))
        feats = meta.features
        for cam in embodiment.cameras():
            if cam.key not in feats:
                if cam.optional or embodiment.config.allow_missing_cameras:
                    continue
                have = sorted(k for k in feats if k.startswith("observation.images"))
                raise ContractError(
                    f"dataset {spec.repo_id}: camera key {cam.key!r} (slot {cam.name!r}) of embodiment "
                    f"{embodiment.name} is missing; the dataset has cameras {have}"
                )
            shp = tuple(feats[cam.key]["shape"])
            hwc = (cam.shape[1], cam.shape[2], cam.shape[0])
            if shp not in (tuple(cam.shape), hwc):
                raise ContractError(
                    f"dataset {spec.repo_id}: camera {cam.key!r} has shape {shp}, embodiment {embodiment.name} "
                    f"declares {hwc} (H, W, C)"
                )
        for vk in (*embodiment.state_keys(), *embodiment.action_keys()):
            if vk.key not in feats:
                raise ContractError(
                    f"dataset {spec.repo_id}: key {vk.key!r} of embodiment {embodiment.name} is missing; "
                    f"the dataset has {sorted(feats)}"
                )
            n = int(feats[vk.key]["shape"][0])
            if n < vk.start + vk.dim:
                raise ContractError(
                    f"dataset {spec.repo_id}: key {vk.key!r} has shape ({n},), embodiment {embodiment.name} "
                    f"reads [{vk.start}:{vk.start + vk.dim}]"
                )


KNOWN_KEYS = (
    "backbone",
    "head",
    "embodiment",
    "optim",
    "data",
    "trainer",
    "eval",
    "run",
    "sim",
    "horizon",
    "recipe_name",
    "notes",
    "source",
    "tokenizer",
    "init",
    "accel",
)


def prepare(cfg: dict[str, Any]) -> Prepared:
    """Everything that can fail on user input, with no files written: first the checks ``plug-vla
    validate`` runs (``validate.check_recipe``), then the inputs on disk, the datasets, the weights."""
    from plug_vla.compose.build import build_policy
    from plug_vla.data.datamodule import VLADataModule
    from plug_vla.data.validate import check_datasets
    from plug_vla.training.validate import check_recipe

    c = check_recipe(cfg)
    cfg = c.cfg
    data, trainer, ev, run, init = (c.sections[k] for k in ("data", "trainer", "eval", "run", "init"))
    source, strategy = c.init, c.strategy
    L.seed_everything(run.seed, workers=True, verbose=False)  # weight init below draws from it
    check_inputs(cfg, data)  # every missing dataset / weights folder at once, with what to fetch
    embodiment = c.embodiment
    if source is not None and init.norm_stats == "policy":
        from plug_vla.embodiments.transforms import StatsError

        try:  # set before the data module, which then keeps them instead of computing the data's
            embodiment.set_stats(source.stats)
        except StatsError as e:
            raise ConfigError(
                f"init.policy: {source.path / 'stats.json'} does not fit embodiment {embodiment.name} "
                f"as the recipe declares it ({e}); fix the recipe's embodiment or set init.norm_stats=data"
            ) from e
    if data.validate:
        check_datasets(data, embodiment)  # every problem with its key and episodes, or no training
    else:
        preflight(data, embodiment)
    dm = VLADataModule(data, embodiment)
    dm.setup()  # opens datasets, computes model-space stats (train split only) into the embodiment
    policy = build_policy(
        cfg, stats=embodiment.stats, assets=None if source is None else source.path / "assets"
    )
    if source is not None:
        from plug_vla.core.io import IntegrityError

        try:
            policy.load_weights(source.path)
        except IntegrityError as e:
            why = "; ".join(source.differences) or "no setting differs by name"
            raise ConfigError(
                f"init.policy: the recipe builds another network than {source.path}: {e}. "
                f"Recipe vs policy settings: {why}"
            ) from e
        log.info("init: weights from %s, stats from the %s", source.path, init.norm_stats)
    check_wrapped(trainer.strategy, policy)
    return Prepared(cfg, data, trainer, ev, run, dm, policy, strategy, source)


def normalized_action_chunks(embodiment: Any, dm: Any, max_chunks: int = 50_000) -> Any:
    """Every training chunk (N, H, D) in model space, from the vector columns only (FAST fits on these)."""
    import numpy as np
    import torch

    from plug_vla.data.stats import _chunks, episodes_of, vector_columns

    keys = sorted({k.key for k in (*embodiment.state_keys(), *embodiment.action_keys())})
    horizon = int(dm.config.horizon)
    out = []
    for src in dm.train_sources:
        cols = vector_columns(src.ds, keys)
        for _, sl in episodes_of(cols):
            acts = {
                k.key: torch.as_tensor(_chunks(cols[k.key][sl], horizon)[0]) for k in embodiment.action_keys()
            }
            state = {k.key: torch.as_tensor(cols[k.key][sl]) for k in embodiment.state_keys()}
            out.append(embodiment.normalize_actions(acts, state))
    chunks = torch.cat(out).float()
    if len(chunks) > max_chunks:
        idx = np.random.default_rng(0).choice(len(chunks), max_chunks, replace=False)
        chunks = chunks[torch.as_tensor(np.sort(idx))]
    return chunks


RUN_DIR_ENV = "PLUG_VLA_RUN_DIR"  # set by rank 0 for the processes Lightning launches (DDP/FSDP)


def not_rank_zero() -> bool:
    """Whether this process is a rank > 0 of a distributed run, from the launchers' environment
    (Lightning's own launcher sets LOCAL_RANK / NODE_RANK for the processes it starts; torchrun RANK)."""
    return any(
        int(os.environ.get(k, "0") or 0) > 0 for k in ("RANK", "LOCAL_RANK", "NODE_RANK", "GROUP_RANK")
    )


def make_run_dir(cfg: dict[str, Any], run: RunConfig, child: bool = False) -> Path:
    if run.dir:
        return Path(run.dir)
    if child and os.environ.get(RUN_DIR_ENV):
        return Path(os.environ[RUN_DIR_ENV])
    if child or int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise ConfigError(
            "run.dir: processes started by an external launcher (torchrun, SLURM) must share one "
            "run directory; set run.dir"
        )
    name = str(cfg.get("recipe_name", "recipe")).replace("/", "-")
    return Path(run.root) / name / time.strftime("%Y%m%d-%H%M%S")


def full_state_for_policy(trainer: Any) -> dict[str, Any] | None:
    """Under FSDP each rank holds a shard: gather the full weights (a collective every rank must
    enter; rank 0 receives them, on the CPU) for the policy directory. None for other strategies."""
    from lightning.pytorch.strategies import FSDPStrategy

    if not isinstance(trainer.strategy, FSDPStrategy) or trainer.world_size < 2:
        return None
    from torch.distributed.fsdp import FullStateDictConfig, StateDictType
    from torch.distributed.fsdp import FullyShardedDataParallel as FSDP

    model = trainer.strategy.model
    with FSDP.state_dict_type(
        model, StateDictType.FULL_STATE_DICT, FullStateDictConfig(offload_to_cpu=True, rank0_only=True)
    ):
        state = model.state_dict()
    return state if trainer.is_global_zero else None


class _DropAdverts(logging.Filter):
    """Lightning logs a product tip at every Trainer start; it is noise in a training log."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "litlogger" not in record.getMessage()


ERROR_FILE = "error.txt"  # a failed run's traceback, in its run directory
INTERRUPTED_FILE = "interrupted.txt"  # an interrupted run's step and resume command


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) during training: the step it stopped at, the kept run directory, and the
    command that resumes it. A KeyboardInterrupt, so callers that stop on Ctrl-C still stop."""

    def __init__(self, step: int, run_dir: Path, resume: str, checkpoint: str | None) -> None:
        self.step, self.run_dir, self.resume, self.checkpoint = step, run_dir, resume, checkpoint
        where = (
            f"from checkpoint {checkpoint}"
            if checkpoint
            else "no checkpoint was written, so it starts again from step 0"
        )
        super().__init__(
            f"interrupted at step {step}, resume with {resume}\n({where}; run directory kept: {run_dir})"
        )


def resume_command(command: Sequence[str] | None, cfg: dict[str, Any], run_dir: Path) -> str:
    """The command line that continues this run: the one that started it with its run.dir and
    run.resume overrides replaced (``++`` adds or overrides, whatever the recipe holds)."""
    base = list(command or ["plug-vla", "train", str(cfg.get("recipe_name", "<recipe>"))])
    base = [a for a in base if not a.lstrip("+~").startswith(("run.dir=", "run.resume="))]
    return shlex.join([*base, f"++run.dir={run_dir.resolve()}", "++run.resume=auto"])


def device_stats_on(t: TrainerConfig) -> bool:
    """Whether ``trainer.device_stats`` adds Lightning's DeviceStatsMonitor ("auto": on CUDA only)."""
    import torch

    acc = str(t.accelerator).lower()
    cuda = acc in ("gpu", "cuda") or (acc == "auto" and torch.cuda.is_available())
    if t.device_stats == "auto":
        return cuda
    if t.device_stats and acc in ("cpu", "auto") and not cuda:
        import importlib.util

        if importlib.util.find_spec("psutil") is None:  # Lightning's CPU stats come from psutil
            raise ConfigError("trainer.device_stats=true on the CPU needs psutil (pip install psutil)")
    return bool(t.device_stats)


class StopOnInterrupt(L.Callback):
    """The first Ctrl-C finishes the optimizer step under way, writes a checkpoint there and stops
    (so ``run.resume=auto`` continues from that very step); a second one stops at once through
    Lightning's own handling (resume then continues from the newest checkpoint)."""

    def __init__(self, checkpoint: Any) -> None:
        self.checkpoint = checkpoint
        self.requested = False
        self._prev: Any = None

    def install(self) -> None:
        if threading.current_thread() is threading.main_thread():
            self._prev = signal.signal(signal.SIGINT, self._on_sigint)

    def uninstall(self) -> None:
        if self._prev is not None:
            signal.signal(signal.SIGINT, self._prev)
            self._prev = None

    def _on_sigint(self, signum: int, frame: Any) -> None:
        if self.requested:
            self.uninstall()
            raise KeyboardInterrupt
        self.requested = True
        print(
            "\nCtrl-C: finishing this step and writing a checkpoint (Ctrl-C again stops at once)",
            file=sys.stderr,
            flush=True,
        )

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        if not self.requested or (batch_idx + 1) % max(1, trainer.accumulate_grad_batches):
            return
        if trainer.global_step > 0:
            self.checkpoint.save(trainer, pl_module)
        trainer.should_stop = True


def _latest_checkpoint(ckpt_dir: Path) -> str | None:
    latest = ckpt_dir / "latest"
    return str(ckpt_dir / latest.read_text().strip()) if latest.is_file() else None


def _keep_failed(run_dir: Path, exc: BaseException, step: int) -> None:
    """A failed run keeps its directory (config, logs, checkpoints) and says where it is."""
    import traceback

    text = "".join(traceback.format_exception(exc))
    (run_dir / ERROR_FILE).write_text(f"training failed at step {step}\n\n{text}")
    print(
        f"training failed at step {step}; run directory kept: {run_dir} ({ERROR_FILE} holds the error)",
        file=sys.stderr,
        flush=True,
    )


def train(
    cfg: dict[str, Any], *, quiet: bool = False, command: Sequence[str] | None = None
) -> dict[str, Any]:
    """Run a resolved recipe. Returns paths and final metrics.

    ``command``: the command line that started the run (``plug-vla train <recipe> <overrides>``),
    from which an interruption's resume hint is made. A failure keeps the run directory with
    ``error.txt``; Ctrl-C keeps it with ``interrupted.txt`` and raises ``TrainingInterrupted``."""
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.pytorch"):
        logging.getLogger(name).addFilter(_DropAdverts())
    import torch
    from lightning.pytorch.callbacks import LearningRateMonitor
    from lightning.pytorch.loggers import CSVLogger

    from plug_vla.training.callbacks import SimEvalCallback, StepLog
    from plug_vla.training.checkpoint import AtomicCheckpoint, DirCheckpointIO, find_resume, verify_resume
    from plug_vla.training.faults import fault_callbacks

    p = prepare(cfg)
    if note := train_note(accel_config(p.cfg)):
        log.warning(note)
    if p.run.threads:
        torch.set_num_threads(p.run.threads)
    L.seed_everything(p.run.seed, workers=True, verbose=False)
    # A process Lightning launched for rank > 0 re-runs this command: it finds the run directory in
    # the environment and leaves writing the run's files to rank 0.
    child = not_rank_zero()
    run_dir = make_run_dir(cfg, p.run, child)
    run_dir.mkdir(parents=True, exist_ok=True)
    set_env = not child
    if set_env:
        os.environ[RUN_DIR_ENV] = str(run_dir)
    trainer: Any = None
    stopper: StopOnInterrupt | None = None
    try:
        if not child:
            (run_dir / "config.json").write_text(json.dumps(cfg, indent=1, default=str))
            try:
                from omegaconf import OmegaConf

                (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(cfg)))
            except Exception:  # pragma: no cover - yaml is a convenience copy
                pass
        if p.policy.head.needs_fit and p.init is None:  # a fine-tune keeps its directory's vocabulary
            p.policy.head.fit(normalized_action_chunks(p.policy.embodiment, p.datamodule))
        if hasattr(p.policy.backbone, "fit_text") and p.init is None:
            p.policy.backbone.fit_text(p.datamodule.tasks())
        t = p.trainer
        loggers: list[Any] = []
        if "csv" in t.logger:
            loggers.append(CSVLogger(str(run_dir), name="logs", version=""))
        if "wandb" in t.logger:
            from lightning.pytorch.loggers import WandbLogger

            os.environ.setdefault("WANDB_MODE", t.wandb_mode)
            loggers.append(
                WandbLogger(project=t.wandb_project, save_dir=str(run_dir), offline=t.wandb_mode == "offline")
            )
        ckpt_dir = run_dir / "checkpoints"
        checkpoint = AtomicCheckpoint(
            ckpt_dir, every_n_steps=t.checkpoint_every_n_steps, keep=t.keep_checkpoints
        )
        stopper = StopOnInterrupt(checkpoint)
        callbacks: list[Any] = [checkpoint, stopper, LearningRateMonitor(logging_interval="step")]
        if t.ema_decay is not None:
            from lightning.pytorch.callbacks import EMAWeightAveraging

            callbacks.append(EMAWeightAveraging(decay=t.ema_decay, update_starting_at_step=t.ema_start_step))
        if t.step_log != "off":
            callbacks.append(StepLog(run_dir / "steps.jsonl", batches=t.step_log == "batches"))
        callbacks += fault_callbacks()  # none unless a test sets PLUG_VLA_FAULT_NAN_AT
        if device_stats_on(t):
            from lightning.pytorch.callbacks import DeviceStatsMonitor

            callbacks.append(DeviceStatsMonitor())
        sim_eval = None
        if p.eval.every_n_steps > 0:
            sim_eval = SimEvalCallback(
                p.eval.every_n_steps,
                p.eval.episodes,
                cfg["sim"],
                seed_offset=p.eval.seed_offset,
                out_dir=run_dir / "eval",
                replan_every=p.eval.replan_every,
                chunking=p.eval.chunking,
                video=p.eval.video,
            )
            callbacks.append(sim_eval)
        trainer = L.Trainer(
            default_root_dir=str(run_dir),
            max_steps=t.max_steps,
            max_epochs=t.max_epochs if t.max_epochs is not None else -1,
            accelerator=t.accelerator,
            devices=t.devices,
            strategy=p.strategy,
            num_nodes=t.num_nodes,
            precision=t.precision,
            accumulate_grad_batches=t.accumulate_grad_batches,
            gradient_clip_val=t.gradient_clip_val,
            log_every_n_steps=max(1, min(t.log_every_n_steps, t.max_steps))
            if t.max_steps > 0
            else t.log_every_n_steps,
            val_check_interval=t.val_check_interval,
            check_val_every_n_epoch=t.check_val_every_n_epoch,
            limit_val_batches=None if p.data.val_fraction > 0 else 0,
            enable_progress_bar=t.enable_progress_bar and not quiet,
            enable_model_summary=not quiet,
            deterministic=t.deterministic,
            logger=loggers,
            callbacks=callbacks,
            plugins=[DirCheckpointIO()] if DirCheckpointIO.fits(p.strategy) else [],
            num_sanity_val_steps=0,
        )
        ckpt_path = None
        if p.run.resume == "auto":
            point = find_resume(ckpt_dir, clean=trainer.is_global_zero)
            point.report()
            ckpt_path = str(point.path) if point.path else None
        elif p.run.resume:
            ckpt_path = verify_resume(p.run.resume)  # a directory named by hand is verified too
        if trainer.world_size == 1:  # ranks of a distributed run would stop at different steps
            stopper.install()
        try:
            trainer.fit(p.policy, datamodule=p.datamodule, ckpt_path=ckpt_path)
        finally:
            stopper.uninstall()
        if stopper.requested:
            raise KeyboardInterrupt
        policy_dir = None
        full = full_state_for_policy(trainer)  # every rank takes part under FSDP
        if trainer.is_global_zero:
            policy_dir = p.policy.save_policy_dir(run_dir / "policy", state=full)
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if hasattr(v, "item")}
        rank = trainer.global_rank
        result = {
            "run_dir": str(run_dir),
            "policy_dir": str(policy_dir) if policy_dir else None,
            "metrics": metrics,
            "steps": trainer.global_step,
            "rank": rank,
            "world_size": trainer.world_size,
        }
        if sim_eval is not None:  # rank 0 evaluates; the others record their waits at the barrier
            result["sim_eval"] = {"rows": sim_eval.history, "waits": sim_eval.waits}
        name = "result.json" if rank == 0 else f"result.rank{rank}.json"
        (run_dir / name).write_text(json.dumps(result, indent=1))
        return result
    except BaseException as e:
        if child:
            raise
        step = int(trainer.global_step) if trainer is not None else 0
        # Lightning turns a Ctrl-C inside fit into sys.exit(1) after its own shutdown
        lightning_exit = isinstance(e, SystemExit) and trainer is not None and trainer.interrupted
        requested = stopper is not None and stopper.requested  # a loader worker may die of the same ^C
        if isinstance(e, KeyboardInterrupt) or lightning_exit or requested:
            stop = TrainingInterrupted(
                step,
                run_dir,
                resume_command(command, cfg, run_dir),
                _latest_checkpoint(run_dir / "checkpoints"),
            )
            (run_dir / INTERRUPTED_FILE).write_text(str(stop) + "\n")
            raise stop from None
        _keep_failed(run_dir, e, step)
        raise
    finally:
        if set_env:
            os.environ.pop(RUN_DIR_ENV, None)
