"""VLADataModule on real lerobot-written datasets: chunks, uint8 across workers, cache, mixing, split, VLM."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from plug_vla.core.contracts import split_cotrain_batch
from plug_vla.data.datamodule import (
    DataConfig,
    DatasetSpec,
    HomogeneousBatchSampler,
    VLADataModule,
    VLMCotrainConfig,
    split_episodes,
)
from plug_vla.data.stats import model_space_stats

from .conftest import koch, libero

H = 4


def dm_for(roots, emb, **kw) -> VLADataModule:
    specs = [r if isinstance(r, DatasetSpec) else DatasetSpec("t", str(r)) for r in roots]
    cfg = DataConfig(
        datasets=specs, batch_size=kw.pop("batch_size", 4), horizon=H, num_workers=kw.pop("workers", 0), **kw
    )
    return VLADataModule(cfg, emb)


def test_batches_from_worker_processes_are_uint8_chunks(libero_root) -> None:
    emb = libero()
    dm = dm_for([libero_root], emb, workers=1, val_fraction=0.0)
    dm.setup("fit")
    loader = dm.train_dataloader()
    assert loader.num_workers == 1 and loader.persistent_workers
    n = 0
    for batch in loader:
        n += 1
        for cam in emb.cameras():
            assert batch[cam.key].dtype == torch.uint8 and batch[cam.key].shape == (4, 3, 16, 16)
        assert batch["action"].shape == (4, H, 7) and batch["action_is_pad"].shape == (4, H)
        obs, target = emb.encode(batch)  # what the policy's training_step does
        obs.check(emb.schema)
        target.check(H, emb.schema.action_dim)
    assert n == 20 // 4
    # stats were computed in model space from the train split
    assert emb.stats is not None and "state:observation.state:0:8" in emb.stats


def test_cache_decoded_items_equal_lerobot_items(libero_root) -> None:
    plain = dm_for([libero_root], libero(), val_fraction=0.0)
    cached = dm_for([libero_root], libero(), val_fraction=0.0, cache_decoded=True)
    plain.setup(), cached.setup()
    a, b = plain.train_sources[0], cached.train_sources[0]
    assert len(a) == len(b) == 20
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert set(x) == set(y)
        for k in x:
            if isinstance(x[k], torch.Tensor):
                assert x[k].dtype == y[k].dtype and torch.equal(x[k], y[k]), (i, k)
            else:
                assert x[k] == y[k]


def test_split_by_episode(write) -> None:
    emb = libero()
    root = write(emb, "libero4", episodes=4, frames=6, seed=3)
    dm = dm_for([root], emb, val_fraction=0.25, cache_decoded=True)
    dm.setup()
    (train,), (val,) = dm.train_episodes, dm.val_episodes
    assert len(val) == 1 and set(train) | set(val) == {0, 1, 2, 3} and not set(train) & set(val)
    train_eps = {int(dm.train_sources[0][i]["episode_index"]) for i in range(len(dm.train_sources[0]))}
    val_eps = {int(b) for batch in dm.val_dataloader() for b in batch["episode_index"]}
    assert train_eps == set(train) and val_eps == set(val)
    # the stats come from the train episodes only
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ref = libero()
    ref_stats = model_space_stats(ref, LeRobotDataset("t", root=root, episodes=train), horizon=H)
    assert emb.stats["action:action:0:6"]["mean"] == pytest.approx(ref_stats["action:action:0:6"]["mean"])
    assert split_episodes(range(10), 0.2, 0) == split_episodes(range(10), 0.2, 0)  # reproducible


def test_weighted_mixing_follows_weights_not_sizes(libero_root, write) -> None:
    small, big = libero_root, write(libero(), "libero-big", episodes=4, frames=10, seed=1)
    dm = dm_for(
        [DatasetSpec("a", str(small), weight=3.0), DatasetSpec("b", str(big), weight=1.0)],
        libero(),
        val_fraction=0.0,
        cache_decoded=True,
        samples_per_epoch=4000,
    )
    loader = dm.vla_train_dataloader()
    idx = np.fromiter(iter(loader.sampler), dtype=np.int64)
    share_small = float((idx < 20).mean())  # ConcatDataset: the first 20 frames are dataset a
    assert len(idx) == 4000 and abs(share_small - 0.75) < 0.04
    batch = next(iter(loader))
    assert set(batch["dataset_index"].tolist()) <= {0, 1}


def test_homogeneous_batches_for_two_embodiments(libero_root, write) -> None:
    emb_a, emb_b = libero(), koch()
    root_b = write(emb_b, "koch")
    cfg = DataConfig(
        datasets=[
            DatasetSpec("a", str(libero_root), embodiment="libero"),
            DatasetSpec("b", str(root_b), embodiment="koch", weight=2.0),
        ],
        batch_size=4,
        horizon=H,
        num_workers=0,
        val_fraction=0.0,
        cache_decoded=True,
        mix="batch",
        samples_per_epoch=40,
    )
    dm = VLADataModule(cfg, {"libero": emb_a, "koch": emb_b})
    by_index = {0: emb_a, 1: emb_b}
    seen = set()
    for batch in dm.train_dataloader():
        d = set(batch["dataset_index"].tolist())
        assert len(d) == 1
        (d,) = d
        seen.add(d)
        obs, target = by_index[d].encode(batch)
        target.check(H, by_index[d].schema.action_dim)
    assert seen == {0, 1}
    with pytest.raises(Exception, match="mix: batch"):
        VLADataModule(DataConfig(datasets=cfg.datasets), {"libero": emb_a, "koch": emb_b})


def test_homogeneous_sampler_validation_order() -> None:
    s = HomogeneousBatchSampler([5, 3], [1, 1], batch_size=2, num_batches=5, shuffle=False)
    assert list(s) == [[0, 1], [2, 3], [4], [5, 6], [7]]


def test_vlm_cotraining_batches(libero_root, tmp_path) -> None:
    from torchvision.io import write_png

    rows = []
    for i in range(3):
        write_png(torch.randint(0, 255, (3, 20 + i, 24), dtype=torch.uint8), str(tmp_path / f"im{i}.png"))
        rows.append({"image": f"im{i}.png", "prompt": f"what is {i}?", "answer": f"thing {i}"})
    (tmp_path / "vlm.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    vlm = VLMCotrainConfig(
        path=str(tmp_path / "vlm.jsonl"), batch_size=2, loss_scale=0.1, image_size=(16, 16)
    )
    dm = dm_for([libero_root], libero(), val_fraction=0.0, cache_decoded=True, vlm=vlm)
    dm.setup()
    combined = dm.train_dataloader()
    batch = next(iter(combined))
    if isinstance(batch, tuple):  # CombinedLoader yields (batch, batch_idx, dataloader_idx)
        batch = batch[0]
    vla, vlm_batch = split_cotrain_batch(batch)
    assert vla["action"].shape == (4, H, 7)
    assert vlm_batch is not None and vlm_batch["image"].shape == (2, 3, 16, 16)
    assert vlm_batch["image"].dtype == torch.uint8 and len(vlm_batch["prompt"]) == 2
    assert vlm_batch["loss_scale"] == 0.1
    plain = {"action": torch.zeros(1)}
    assert split_cotrain_batch(plain) == (plain, None)


def test_missing_keys_fail_before_training(libero_root) -> None:
    with pytest.raises(Exception, match="lacks keys.*observation.images.laptop"):
        dm_for([libero_root], koch()).setup()


def test_resumable_sampler_order_position_and_ranks() -> None:
    """The epoch order is a function of (seed, epoch); a resume after k samples yields the rest of it;
    ranks take disjoint interleaved shares of the same order."""
    from plug_vla.data.datamodule import ResumableSampler

    w = torch.tensor([1.0, 2.0, 3.0, 4.0, 0.0, 5.0])
    a, b = ResumableSampler(w, 40, seed=7), ResumableSampler(w, 40, seed=7)
    e0 = list(a)
    assert e0 == list(b) and len(e0) == len(a) == 40 and 4 not in e0  # zero weight: never drawn
    a.set_epoch(1)
    assert list(a) != e0
    b.resume(1, 12)
    assert list(b) == list(a)[12:]
    b.set_epoch(2)  # the skip applies to the resumed epoch only
    assert len(list(b)) == 40
    ranks = [ResumableSampler(w, 40, seed=7, num_replicas=2, rank=r) for r in (0, 1)]
    r0, r1 = (list(s) for s in ranks)
    assert r0 == e0[0::2] and r1 == e0[1::2] and len(ranks[0]) == 20
    ranks[1].resume(0, 12)  # 12 samples of the epoch consumed over both ranks
    assert list(ranks[1]) == e0[13::2]


def test_homogeneous_sampler_resumes_mid_epoch() -> None:
    s = HomogeneousBatchSampler([5, 3], [1, 1], batch_size=2, num_batches=6, seed=3)
    e0, e1 = list(s), list(s)
    assert e0 != e1 and s.epoch == 1
    r = HomogeneousBatchSampler([5, 3], [1, 1], batch_size=2, num_batches=6, seed=3)
    r.resume(1, 4)  # 4 samples = 2 batches into epoch 1
    assert list(r) == e1[2:] and r.epoch == 1
    assert len(list(r)) == 6  # the next epoch is whole
