"""VLADataModule: LeRobot v3.0 datasets -> collated dict batches that ``Embodiment.encode`` consumes.

- Reading is lerobot's own ``LeRobotDataset`` (offline, ``root=``); action chunks come from
  ``delta_timestamps`` that the embodiment derives (``embodiment.delta_timestamps(fps, horizon)``).
- Video decoding runs in the DataLoader workers, and images leave a worker as uint8 (lerobot's
  ``return_uint8`` for videos, a conversion for image features), so the main process receives a
  quarter of the bytes float32 would take and nothing but uint8 pixels.
- ``cache_decoded`` decodes every frame once into an in-memory uint8 tensor: on a 2-core machine
  per-sample video decoding dominates a small dataset's step time.
- Several datasets mix with weights: a weighted sampler over a ConcatDataset (``mix: sample``), or
  homogeneous batches per dataset (``mix: batch``) when datasets belong to different embodiments
  (every batch has one key layout; ``dataset_index`` tells which).
- Train/val split by whole episodes; optional VLM co-training batches from an image+text JSONL.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import lightning as L
import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset, DistributedSampler, Sampler

from plug_vla.core.contracts import ContractError
from plug_vla.data.stats import episodes_of, model_space_stats, vector_columns
from plug_vla.embodiments.base import Embodiment

log = logging.getLogger(__name__)

META_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index", "task")


@dataclass
class DatasetSpec:
    """One LeRobot dataset on disk. ``weight``: its share of training samples (not its size)."""

    repo_id: str
    root: str
    weight: float = 1.0
    episodes: list[int] | None = None  # restrict to these episodes before the train/val split
    embodiment: str | None = None  # key into the embodiments mapping (multi-embodiment training)
    fetch: str | None = (
        None  # how to get the dataset when ``root`` is missing ({path}: the root); errors show it
    )


@dataclass
class VLMCotrainConfig:
    """Image+text pairs trained alongside the actions (VLM co-training, StarVLA's ``vlm_data``).

    ``path``: a JSONL file, one ``{"image": <path relative to the file>, "prompt": str, "answer": str}``
    per line, or a LLaVA-format JSON list (``{"image": ..., "conversations": [{"from": "human",
    "value": ...}, {"from": "gpt", "value": ...}, ...]}``, StarVLA's ``llava_json``), each human/gpt
    turn pair one sample. ``None`` (a recipe's default) trains on actions only. Batches are
    ``{"image": uint8 (B, 3, H, W), "prompt": [str], "answer": [str], "loss_scale": float}``; the
    policy adds ``loss_scale * vlm_loss`` to the action loss.
    """

    path: str | None = None
    batch_size: int = 4
    loss_scale: float = 0.1
    image_size: tuple[int, int] = (224, 224)  # (H, W) every image is resized to, so batches collate
    num_workers: int = 0
    image_root: str | None = None  # images are relative to this folder (default: the file's folder)
    fetch: str | None = None  # how to get ``path`` when it is missing ({path}); errors show it


@dataclass
class DataConfig:
    datasets: list[DatasetSpec] = field(default_factory=list)
    batch_size: int = 8
    horizon: int | None = None  # action chunk length (default: embodiment.config.horizon, else 1)
    num_workers: int = 2
    val_fraction: float = 0.1  # share of each dataset's episodes held out (at least one if > 0)
    split_seed: int = 0
    cache_decoded: bool = False
    cache_max_bytes: int = 8 * 2**30
    pin_memory: bool | None = None  # None: pin when CUDA is available
    persistent_workers: bool = True
    prefetch_factor: int | None = None
    # None: the platform default (fork on Linux, cheap); "spawn" avoids forking a threaded process
    # at the price of importing torch + lerobot in every worker
    multiprocessing_context: str | None = None
    mix: Literal["sample", "batch"] = "sample"
    samples_per_epoch: int | None = None  # training samples per epoch (default: all train frames)
    video_backend: str | None = None  # lerobot's default (torchcodec) unless set
    tolerance_s: float = 1e-4
    compute_stats: bool = True  # model-space stats from the train split when the embodiment has none
    drop_last: bool = True
    vlm: VLMCotrainConfig | None = None
    # training runs plug_vla.data.validate on every dataset first and refuses to start on a problem;
    # false skips it (only the metadata preflight of keys and shapes remains)
    validate: bool = True


def _to_uint8(img: torch.Tensor) -> torch.Tensor:
    if img.dtype == torch.uint8:
        return img
    return (img.float() * 255.0).round_().clamp_(0, 255).to(torch.uint8)


def _from_decoder(e: BaseException) -> bool:
    """Whether an exception was raised inside video decoding (lerobot's video_utils, torchcodec, PyAV)."""
    tb = e.__traceback__
    while tb is not None:
        name = tb.tb_frame.f_code.co_filename.replace("\\", "/")
        if "video_utils" in name or "/torchcodec/" in name or "/av/" in name:
            return True
        tb = tb.tb_next
    return False


def media_error(ds: Any, i: int, e: BaseException) -> Exception:
    """The clean error for sample ``i`` of a LeRobotDataset whose video does not decode."""
    from plug_vla.data.validate import MediaError

    try:
        ep = int(ds.hf_dataset[int(i)]["episode_index"])
    except Exception:  # noqa: BLE001 - the episode is a courtesy; the decode error is the point
        ep = -1
    where = f"episode {ep}" if ep >= 0 else f"sample {i}"
    first = (str(e).strip().splitlines() or [""])[0][:300]
    return MediaError(
        f"dataset {ds.root}: the video frames of {where} do not decode ({type(e).__name__}: {first}); "
        f"plug-vla data validate {ds.root} lists every damaged episode (re-encode or drop them)"
    )


class FrameSource(Dataset):
    """One LeRobotDataset (one split) as the worker sees it: only the keys the embodiment reads,
    images as uint8 and a ``dataset_index``."""

    def __init__(self, ds: Any, keys: Sequence[str], cameras: Sequence[str], dataset_index: int) -> None:
        self.ds, self.cameras, self.dataset_index = ds, list(cameras), dataset_index
        pads = [f"{k}_is_pad" for k in (ds.delta_timestamps or {})]
        self.keys = {*keys, *pads, *META_KEYS}

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> dict[str, Any]:
        try:
            item = self.ds[i]
        except Exception as e:
            if _from_decoder(e):
                raise media_error(self.ds, i, e) from e
            raise
        out = {k: v for k, v in item.items() if k in self.keys}
        for c in self.cameras:
            if c in out:
                out[c] = _to_uint8(out[c])
        out["dataset_index"] = torch.tensor(self.dataset_index)
        return out


class CachedFrames(Dataset):
    """Every frame of one split decoded once into uint8 memory; items match LeRobotDataset's.

    Vector columns are held as tensors and action chunks are gathered by index arithmetic with
    LeRobot's padding rule (indices clamped to the episode, ``<key>_is_pad`` beyond it).
    """

    def __init__(
        self,
        ds: Any,
        keys: Sequence[str],
        cameras: Sequence[str],
        dataset_index: int,
        delta_timestamps: Mapping[str, Sequence[float]],
        max_bytes: int,
        video_backend: str | None = None,
    ) -> None:
        meta = ds.meta
        self.ds, self.video_backend = ds, video_backend
        self.dataset_index = dataset_index
        self.fps = float(meta.fps)
        vec_keys = [k for k in keys if k not in cameras]
        cols = vector_columns(ds, vec_keys)
        hf = ds.hf_dataset.with_format("numpy", columns=["timestamp", "frame_index", "index", "task_index"])
        self.n = len(cols["episode_index"])
        self.scalar = {k: tuple(meta.features[k]["shape"]) == (1,) for k in vec_keys}
        self.vectors = {k: torch.as_tensor(cols[k], dtype=torch.float32) for k in vec_keys}
        self.meta_cols = {
            "episode_index": torch.as_tensor(cols["episode_index"]),
            "timestamp": torch.as_tensor(np.asarray(hf["timestamp"], dtype=np.float32)),
            "frame_index": torch.as_tensor(np.asarray(hf["frame_index"], dtype=np.int64)),
            "index": torch.as_tensor(np.asarray(hf["index"], dtype=np.int64)),
            "task_index": torch.as_tensor(np.asarray(hf["task_index"], dtype=np.int64)),
        }
        self.tasks = [str(t) for t in meta.tasks.index]
        start = np.zeros(self.n, dtype=np.int64)
        end = np.zeros(self.n, dtype=np.int64)
        episodes = list(episodes_of(cols))
        for _, sl in episodes:
            start[sl], end[sl] = sl.start, sl.stop
        self.ep_start, self.ep_end = torch.as_tensor(start), torch.as_tensor(end)
        self.deltas = {
            k: torch.as_tensor([round(float(d) * self.fps) for d in v]) for k, v in delta_timestamps.items()
        }
        nbytes = sum(self.n * int(np.prod(self._shape(meta, c))) for c in cameras)
        if nbytes > max_bytes:
            raise MemoryError(
                f"cache_decoded: {ds.repo_id} needs {nbytes / 2**30:.1f} GiB of decoded frames "
                f"(> cache_max_bytes {max_bytes / 2**30:.1f} GiB); decode on the fly instead"
            )
        self.images = {c: self._decode_all(ds, c, episodes) for c in cameras}

    @staticmethod
    def _shape(meta: Any, key: str) -> tuple[int, int, int]:
        h, w, c = meta.features[key]["shape"]
        return int(c), int(h), int(w)

    def _decode_all(self, ds: Any, key: str, episodes: list[tuple[int, slice]]) -> torch.Tensor:
        from lerobot.datasets.video_utils import decode_video_frames

        meta = ds.meta
        out = torch.empty((self.n, *self._shape(meta, key)), dtype=torch.uint8)
        if key not in meta.video_keys:  # image features live in the parquet rows
            for i in range(self.n):
                out[i] = _to_uint8(ds.hf_dataset[i][key])
            return out
        for ep, sl in episodes:
            row = meta.episodes[ep]
            path = ds.root / meta.get_video_file_path(ep, key)
            t0 = row[f"videos/{key}/from_timestamp"]
            ts = [t0 + float(t) for t in self.meta_cols["timestamp"][sl].tolist()]
            try:
                frames = decode_video_frames(path, ts, ds.tolerance_s, self.video_backend, return_uint8=True)
            except Exception as e:
                raise media_error(ds, sl.start, e) from e
            out[sl] = _to_uint8(frames)
        return out

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, Any]:
        i = int(i)
        item: dict[str, Any] = {k: v[i].clone() for k, v in self.meta_cols.items()}
        for k, v in self.vectors.items():
            if k in self.deltas:
                idx = i + self.deltas[k]
                lo, hi = int(self.ep_start[i]), int(self.ep_end[i])
                item[f"{k}_is_pad"] = (idx < lo) | (idx >= hi)
                rows = v[idx.clamp(lo, hi - 1)]
            else:
                rows = v[i]
            item[k] = rows[..., 0] if self.scalar[k] else rows.clone()
        for c, imgs in self.images.items():
            item[c] = imgs[i]
        item["task"] = self.tasks[int(item["task_index"])]
        item["dataset_index"] = torch.tensor(self.dataset_index)
        return item


class HomogeneousBatchSampler(Sampler[list[int]]):
    """Batches drawn from one dataset at a time (dataset chosen by weight): one key layout per batch.

    Each iteration is one epoch; its batches are a function of (seed, epoch), and ``resume`` makes
    the next iteration continue an epoch after its first ``skip`` batches (exact resume).
    """

    def __init__(
        self,
        sizes: Sequence[int],
        weights: Sequence[float],
        batch_size: int,
        num_batches: int,
        seed: int = 0,
        shuffle: bool = True,
    ) -> None:
        self.sizes, self.batch_size = list(sizes), batch_size
        self.num_batches, self.shuffle = num_batches, shuffle
        w = np.asarray(weights, dtype=np.float64)
        self.p = w / w.sum()
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)[:-1]]).astype(np.int64)
        self.seed, self.epoch = seed, 0
        self.num_replicas = 1
        self._iterated = False
        self._resume: tuple[int, int] | None = None

    def __len__(self) -> int:
        return self.num_batches

    def resume(self, epoch: int, consumed_samples: int) -> None:
        self._resume = (int(epoch), int(consumed_samples) // self.batch_size)

    def __iter__(self) -> Iterator[list[int]]:
        if not self.shuffle:  # validation: every frame once, dataset by dataset
            for d, n in enumerate(self.sizes):
                for a in range(0, n, self.batch_size):
                    yield [int(self.offsets[d] + j) for j in range(a, min(n, a + self.batch_size))]
            return
        skip = 0
        if self._resume is not None:
            self.epoch, skip = self._resume
            self._resume = None
        elif self._iterated:
            self.epoch += 1
        self._iterated = True
        rng = np.random.default_rng(self.seed + self.epoch)
        for b in range(self.num_batches):  # skipped batches are drawn too: the sequence stays the same
            d = int(rng.choice(len(self.sizes), p=self.p))
            n = self.sizes[d]
            idx = rng.choice(n, size=self.batch_size, replace=n < self.batch_size)
            if b >= skip:
                yield [int(self.offsets[d] + j) for j in idx]


class ResumableSampler(DistributedSampler):
    """Weighted sampling with replacement whose order is a function of (seed, epoch) only, and whose
    position survives a checkpoint: an epoch resumed after k samples yields exactly what the
    uninterrupted epoch yields after k.

    The same distribution as ``WeightedRandomSampler`` (``torch.multinomial`` with replacement). It
    shards the epoch over ranks itself (rank r takes every world_size-th sample), and being a
    ``DistributedSampler`` Lightning leaves it alone instead of wrapping it.
    """

    def __init__(
        self, weights: torch.Tensor, num_samples: int, seed: int = 0, num_replicas: int = 1, rank: int = 0
    ) -> None:
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} not in [0, {num_replicas})")
        self.weights = torch.as_tensor(weights, dtype=torch.double)
        self.total = int(num_samples)
        self.seed, self.epoch = int(seed), 0
        self.num_replicas, self.rank = int(num_replicas), int(rank)
        self.num_samples = self.total // self.num_replicas  # per rank, a full epoch
        self.total_size = self.num_samples * self.num_replicas
        self.shuffle, self.drop_last = True, True
        self._skip: tuple[int, int] = (-1, 0)

    def __len__(self) -> int:
        return self.num_samples

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def resume(self, epoch: int, consumed_samples: int) -> None:
        """Continue ``epoch`` after its first ``consumed_samples`` samples (all ranks together)."""
        self.epoch = int(epoch)
        self._skip = (int(epoch), int(consumed_samples))

    def order(self, epoch: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + int(epoch))
        return torch.multinomial(self.weights, self.total, replacement=True, generator=g)

    def __iter__(self) -> Iterator[int]:
        idx = self.order(self.epoch)
        start = self._skip[1] if self._skip[0] == self.epoch else 0
        n = max(0, self.total_size - start) // self.num_replicas
        yield from idx[start + self.rank : start + n * self.num_replicas : self.num_replicas].tolist()


class ResumableDataLoader(DataLoader):
    """A DataLoader whose position is part of the checkpoint (Lightning's ``state_dict`` /
    ``load_state_dict`` protocol for dataloaders).

    ``position()`` returns the batches the training loop has consumed in the current epoch (not the
    batches the workers have prefetched); the state keeps the epoch and that position in samples, so
    a resume with another batch size or world size continues after the same samples and says what
    changes. Worker base seeds come from the loader's own generator, reseeded per epoch, so creating
    the iterator never draws from the global torch RNG (which the resumed run restores exactly).
    """

    def __init__(
        self, *args: Any, position: Callable[[], int] | None = None, seed: int = 0, **kwargs: Any
    ) -> None:
        kwargs.setdefault("generator", torch.Generator().manual_seed(seed))
        super().__init__(*args, **kwargs)
        self.position = position
        self.seed = seed

    @property
    def resumable(self) -> Any:
        bs = self.batch_sampler
        return bs if isinstance(bs, HomogeneousBatchSampler) else self.sampler

    def _batch(self) -> int:
        return int(self.batch_size if self.batch_size is not None else self.batch_sampler.batch_size)

    def __iter__(self) -> Any:
        if self.generator is not None:
            self.generator.manual_seed(self.seed * 1_000_003 + int(getattr(self.resumable, "epoch", 0)))
        return super().__iter__()

    def state_dict(self) -> dict[str, Any]:
        s = self.resumable
        batches = int(self.position()) if self.position is not None else 0
        world = int(getattr(s, "num_replicas", 1))
        return {
            "epoch": int(s.epoch),
            "batches": batches,
            "batch_size": self._batch(),
            "world_size": world,
            "samples": batches * self._batch() * world,
            "seed": int(getattr(s, "seed", 0)),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        s = self.resumable
        bs, world = self._batch(), int(getattr(s, "num_replicas", 1))
        changes = []
        if int(state.get("batch_size", bs)) != bs:
            changes.append(f"batch size {state['batch_size']} -> {bs}")
        if int(state.get("world_size", world)) != world:
            changes.append(f"world size {state['world_size']} -> {world}")
        if int(state.get("seed", getattr(s, "seed", 0))) != int(getattr(s, "seed", 0)):
            changes.append(f"sampler seed {state['seed']} -> {getattr(s, 'seed', 0)}")
        if changes:
            per_step = bs * world
            log.warning(
                "resuming with %s since the checkpoint: the data position is kept in samples (%d samples "
                "into epoch %d), so no sample of this epoch is repeated or skipped, but the remaining batches "
                "are grouped differently and the run no longer matches an uninterrupted one batch for batch; "
                "an optimizer step now sees %d samples instead of %d, and the LR schedule still counts "
                "optimizer steps (%d batches per epoch instead of %d)",
                ", ".join(changes),
                int(state["samples"]),
                int(state["epoch"]),
                per_step,
                int(state["batch_size"]) * int(state["world_size"]),
                len(self),
                (len(self) * per_step) // max(1, int(state["batch_size"]) * int(state["world_size"])),
            )
        s.resume(int(state["epoch"]), int(state["samples"]))


class ImageTextDataset(Dataset):
    """VLM co-training pairs from a JSONL file; images decoded and resized in the worker (uint8)."""

    def __init__(self, cfg: VLMCotrainConfig) -> None:
        if cfg.path is None:
            raise ContractError("data.vlm.path: no VLM co-training file given")
        self.cfg = cfg
        path = Path(cfg.path)
        self.base = Path(cfg.image_root) if cfg.image_root else path.parent
        text = path.read_text()
        if text.lstrip().startswith("["):
            self.rows = llava_rows(json.loads(text), path)
        else:
            self.rows = [json.loads(line) for line in text.splitlines() if line.strip()]
        for i, r in enumerate(self.rows):
            missing = [k for k in ("image", "prompt", "answer") if k not in r]
            if missing:
                raise ContractError(f"{path}:{i + 1}: VLM co-training row lacks {missing}")
        if not self.rows:
            raise ContractError(f"{path}: no VLM co-training samples")

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict[str, Any]:
        from torchvision.io import ImageReadMode, decode_image
        from torchvision.transforms.v2.functional import resize

        r = self.rows[i]
        img = decode_image(str(self.base / r["image"]), mode=ImageReadMode.RGB)
        img = resize(img, list(self.cfg.image_size), antialias=True)
        return {"image": img, "prompt": str(r["prompt"]), "answer": str(r["answer"])}


def llava_rows(items: Sequence[Mapping[str, Any]], path: Path) -> list[dict[str, str]]:
    """LLaVA conversations -> one {image, prompt, answer} row per human/gpt turn pair (with an image)."""
    rows = []
    for i, item in enumerate(items):
        image, turns = item.get("image"), item.get("conversations") or []
        if not image:
            continue  # text-only conversations carry no image for the vision tower
        if isinstance(image, list):
            if len(image) != 1:
                continue  # multi-image samples: one image per sample here
            image = image[0]
        for a, b in zip(turns[::2], turns[1::2], strict=False):
            if a.get("from") != "human" or b.get("from") != "gpt":
                raise ContractError(
                    f"{path}: item {i}: expected human/gpt turns, got {a.get('from')}/{b.get('from')}"
                )
            prompt = str(a.get("value", "")).replace("<image>", "").strip()
            rows.append({"image": str(image), "prompt": prompt, "answer": str(b.get("value", ""))})
    return rows


def split_episodes(episodes: Sequence[int], val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Whole episodes to train / val (frames of one episode never straddle the split)."""
    eps = sorted(int(e) for e in episodes)
    if val_fraction <= 0 or len(eps) < 2:
        return eps, []
    n_val = min(len(eps) - 1, max(1, round(val_fraction * len(eps))))
    rng = np.random.default_rng(seed)
    val = sorted(rng.choice(eps, size=n_val, replace=False).tolist())
    return [e for e in eps if e not in set(val)], val


class VLADataModule(L.LightningDataModule):
    """Lightning DataModule over LeRobot datasets for one embodiment (or several, with ``mix: batch``)."""

    def __init__(self, config: DataConfig, embodiment: Embodiment | Mapping[str, Embodiment]) -> None:
        super().__init__()
        if not config.datasets:
            raise ContractError("data.datasets: at least one dataset is needed")
        for spec in config.datasets:  # offline by design: a wrong root must not turn into a download
            if not (Path(spec.root) / "meta" / "info.json").is_file():
                raise ContractError(
                    f"dataset {spec.repo_id}: no LeRobot dataset at {spec.root} (meta/info.json missing); "
                    "v2.x datasets need converting first (docs/data.md)"
                )
        self.config = config
        self.embodiments: dict[str, Embodiment] = (
            dict(embodiment) if isinstance(embodiment, Mapping) else {"default": embodiment}
        )
        for spec in config.datasets:
            if self._emb_name(spec) not in self.embodiments:
                raise ContractError(
                    f"dataset {spec.repo_id}: embodiment {spec.embodiment!r} not among "
                    f"{sorted(self.embodiments)}"
                )
        if len(self.embodiments) > 1 and config.mix != "batch":
            raise ContractError("several embodiments need data.mix: batch (one key layout per batch)")
        self.train_sources: list[Dataset] = []
        self.val_sources: list[Dataset] = []
        self.train_episodes: list[list[int]] = []
        self.val_episodes: list[list[int]] = []
        self._ready = False

    # -- helpers -------------------------------------------------------------------------------
    def _emb_name(self, spec: DatasetSpec) -> str:
        return spec.embodiment or (next(iter(self.embodiments)) if len(self.embodiments) == 1 else "default")

    @property
    def embodiment(self) -> Embodiment:
        """The embodiment (single-embodiment modules)."""
        if len(self.embodiments) != 1:
            raise ContractError(f"several embodiments: {sorted(self.embodiments)}; use .embodiments")
        return next(iter(self.embodiments.values()))

    def horizon_for(self, emb: Embodiment) -> int:
        return int(self.config.horizon or getattr(emb.config, "horizon", None) or 1)

    def _open(self, spec: DatasetSpec, emb: Embodiment, episodes: list[int], index: int) -> Dataset:
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        c = self.config
        meta = LeRobotDatasetMetadata(spec.repo_id, root=spec.root)
        missing = [k for k in emb.dataset_keys() if k not in meta.features]
        if missing:
            raise ContractError(
                f"dataset {spec.repo_id} ({spec.root}) lacks keys {missing} that embodiment {emb.name} "
                "reads; "
                f"it has {sorted(meta.features)}"
            )
        dts = emb.delta_timestamps(meta.fps, self.horizon_for(emb))
        cameras = [cam.key for cam in emb.cameras()]
        if c.cache_decoded:
            ds = LeRobotDataset(
                spec.repo_id,
                root=spec.root,
                episodes=episodes,
                tolerance_s=c.tolerance_s,
                video_backend=c.video_backend,
            )
            return CachedFrames(
                ds, emb.dataset_keys(), cameras, index, dts, c.cache_max_bytes, c.video_backend
            )
        ds = LeRobotDataset(
            spec.repo_id,
            root=spec.root,
            episodes=episodes,
            delta_timestamps=dts,
            tolerance_s=c.tolerance_s,
            video_backend=c.video_backend,
            return_uint8=True,
        )
        return FrameSource(ds, emb.dataset_keys(), cameras, index)

    # -- Lightning hooks -------------------------------------------------------------------------
    def setup(self, stage: str | None = None) -> None:
        """Split every dataset by episode, open both splits, and set model-space stats if missing."""
        if self._ready:
            return
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        c = self.config
        stats_sets: dict[str, list[Any]] = {}
        for i, spec in enumerate(c.datasets):
            emb = self.embodiments[self._emb_name(spec)]
            meta = LeRobotDatasetMetadata(spec.repo_id, root=spec.root)
            eps = spec.episodes if spec.episodes is not None else list(range(meta.total_episodes))
            train, val = split_episodes(eps, c.val_fraction, c.split_seed + i)
            self.train_episodes.append(train)
            self.val_episodes.append(val)
            self.train_sources.append(self._open(spec, emb, train, i))
            self.val_sources.append(self._open(spec, emb, val, i) if val else _Empty())
            if c.compute_stats and emb.stats is None:  # vector columns of the train split only
                stats_sets.setdefault(self._emb_name(spec), []).append(self.train_sources[-1].ds)
        for name, sets in stats_sets.items():
            emb = self.embodiments[name]
            emb.set_stats(model_space_stats(emb, sets, horizon=self.horizon_for(emb)))
            log.info("model-space stats for %s from %d train dataset(s)", emb.name, len(sets))
        self._ready = True

    def _loader_kwargs(self, workers: int) -> dict[str, Any]:
        c = self.config
        pin = torch.cuda.is_available() if c.pin_memory is None else c.pin_memory
        kw: dict[str, Any] = {"num_workers": workers, "pin_memory": pin}
        if workers > 0:
            kw["persistent_workers"] = c.persistent_workers
            if c.prefetch_factor is not None:
                kw["prefetch_factor"] = c.prefetch_factor
            if c.multiprocessing_context is not None:
                kw["multiprocessing_context"] = c.multiprocessing_context
        return kw

    def _batches_this_epoch(self) -> int:
        """Batches the training loop has consumed in the current epoch (what a resume skips)."""
        t = self.trainer
        return int(t.fit_loop.epoch_loop.batch_progress.current.processed) if t is not None else 0

    def vla_train_dataloader(self) -> DataLoader:
        self.setup()
        c = self.config
        sizes = [len(s) for s in self.train_sources]
        if sum(sizes) == 0:
            raise ContractError("no training frames (every dataset empty after the split?)")
        weights = [spec.weight if n else 0.0 for spec, n in zip(c.datasets, sizes, strict=True)]
        total = c.samples_per_epoch or sum(sizes)
        concat = ConcatDataset(self.train_sources)
        t = self.trainer
        world, rank = (int(t.world_size), int(t.global_rank)) if t is not None else (1, 0)
        resume = {"position": self._batches_this_epoch, "seed": c.split_seed}
        if c.mix == "batch":
            nb = max(1, total // c.batch_size)
            bs = HomogeneousBatchSampler(sizes, weights, c.batch_size, nb, seed=c.split_seed)
            return ResumableDataLoader(
                concat, batch_sampler=bs, **resume, **self._loader_kwargs(c.num_workers)
            )
        # per-frame weight w_d / n_d: dataset d gets share w_d of the samples whatever its size
        per = torch.cat(
            [
                torch.full((n,), w / n if n else 0.0, dtype=torch.double)
                for n, w in zip(sizes, weights, strict=True)
            ]
        )
        sampler = ResumableSampler(per, num_samples=total, seed=c.split_seed, num_replicas=world, rank=rank)
        return ResumableDataLoader(
            concat,
            batch_size=c.batch_size,
            sampler=sampler,
            drop_last=c.drop_last,
            **resume,
            **self._loader_kwargs(c.num_workers),
        )

    def train_dataloader(self) -> Any:
        loader = self.vla_train_dataloader()
        if self.config.vlm is None or self.config.vlm.path is None:
            return loader
        from lightning.pytorch.utilities import CombinedLoader

        return CombinedLoader({"vla": loader, "vlm": self.vlm_dataloader()}, mode="max_size_cycle")

    def val_dataloader(self) -> DataLoader | list:
        self.setup()
        c = self.config
        sizes = [len(s) for s in self.val_sources]
        if sum(sizes) == 0:
            return []
        concat = ConcatDataset(self.val_sources)
        if c.mix == "batch":
            nb = sum(math.ceil(n / c.batch_size) for n in sizes)
            bs = HomogeneousBatchSampler(sizes, [1.0] * len(sizes), c.batch_size, nb, shuffle=False)
            return DataLoader(concat, batch_sampler=bs, **self._loader_kwargs(min(c.num_workers, 1)))
        return DataLoader(
            concat, batch_size=c.batch_size, shuffle=False, **self._loader_kwargs(min(c.num_workers, 1))
        )

    def vlm_dataloader(self) -> DataLoader:
        v = self.config.vlm
        assert v is not None
        ds = ImageTextDataset(v)
        scale = float(v.loss_scale)

        def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
            out = torch.utils.data.default_collate(items)
            out["loss_scale"] = scale
            return out

        return DataLoader(
            ds,
            batch_size=v.batch_size,
            shuffle=True,
            drop_last=True,
            collate_fn=collate,
            **self._loader_kwargs(v.num_workers),
        )

    def state_dict(self) -> dict[str, Any]:
        """The split is part of the experiment: saved with checkpoints, so a resume keeps it."""
        return {"train_episodes": self.train_episodes, "val_episodes": self.val_episodes}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Resuming with another split would leak val episodes into training: say so loudly."""
        self.setup()
        if state.get("val_episodes") not in (None, self.val_episodes):
            log.warning(
                "the checkpoint's val episodes %s differ from this run's %s (datasets or seed changed)",
                state.get("val_episodes"),
                self.val_episodes,
            )

    def tasks(self) -> list[str]:
        """Every instruction string of every dataset (backbones fit their text vocabulary on these)."""
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        out: list[str] = []
        for spec in self.config.datasets:
            meta = LeRobotDatasetMetadata(spec.repo_id, root=spec.root)
            out += [t for t in meta.tasks.index.tolist() if t not in out]
        return out

    def describe(self) -> str:
        self.setup()
        lines = []
        for spec, tr, va, ts in zip(
            self.config.datasets, self.train_episodes, self.val_episodes, self.train_sources, strict=True
        ):
            lines.append(
                f"{spec.repo_id}: weight {spec.weight}, train {len(tr)} episodes "
                f"({len(ts)} frames), val {len(va)} episodes {va}"
            )
        return "\n".join(lines)


class _Empty(Dataset):
    def __len__(self) -> int:
        return 0

    def __getitem__(self, i: int) -> dict[str, Any]:
        raise IndexError(i)
