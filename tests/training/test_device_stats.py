"""trainer.device_stats: Lightning's own DeviceStatsMonitor in the callbacks, its metrics in the run's
CSV log (the first source document's "track GPU memory"; on the CPU Lightning logs psutil's stats)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from tests.training.test_train import _overrides

# what Lightning's CPU accelerator reports (lightning.pytorch.accelerators.cpu.get_cpu_stats)
CPU_STATS = ("cpu_vm_percent", "cpu_percent", "cpu_swap_percent")


def _columns(run: Path) -> list[str]:
    with open(run / "logs" / "metrics.csv") as f:
        return next(csv.reader(f))


def test_device_stats_true_logs_lightnings_cpu_stats(tiny_demo_dataset: Path, tmp_path: Path) -> None:
    pytest.importorskip("psutil", reason="Lightning's CPU device stats come from psutil")
    from plug_vla.compose.recipes import compose_recipe, resolve
    from plug_vla.training.train import train

    run = tmp_path / "run"
    ov = _overrides(
        tiny_demo_dataset,
        run,
        "trainer.max_steps=2",
        "trainer.accelerator=cpu",
        "trainer.log_every_n_steps=1",
        "trainer.device_stats=true",
    )
    train(resolve(compose_recipe("demo/pick", ov)), quiet=True)
    cols = _columns(run)
    # DeviceStatsMonitor's keys: DeviceStatsMonitor.<hook><separator><stat>, for both batch hooks
    for hook in ("on_train_batch_start", "on_train_batch_end"):
        for stat in CPU_STATS:
            assert any(c.startswith(f"DeviceStatsMonitor.{hook}") and c.endswith(stat) for c in cols), (
                hook,
                stat,
                cols,
            )
    with open(run / "logs" / "metrics.csv") as f:
        rows = [
            r for r in csv.DictReader(f) if r.get(f"DeviceStatsMonitor.on_train_batch_end/{CPU_STATS[0]}")
        ]
    assert rows and 0.0 < float(rows[0][f"DeviceStatsMonitor.on_train_batch_end/{CPU_STATS[0]}"]) <= 100.0


@pytest.mark.parametrize(
    ("value", "accelerator", "cuda", "on"),
    [
        ("auto", "cpu", False, False),
        ("auto", "auto", False, False),
        ("auto", "gpu", False, True),
        ("auto", "auto", True, True),
        (False, "gpu", True, False),
        (True, "cpu", False, True),
    ],
)
def test_auto_means_on_cuda_only(
    value: object, accelerator: str, cuda: bool, on: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    from plug_vla.core.config import bind
    from plug_vla.training.train import TrainerConfig, device_stats_on

    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    t = bind(TrainerConfig, {"device_stats": value, "accelerator": accelerator}, where="trainer")
    assert device_stats_on(t) is on


def test_device_stats_bad_value_names_the_key() -> None:
    from plug_vla.core.config import ConfigError, bind
    from plug_vla.training.train import TrainerConfig

    with pytest.raises(ConfigError, match=r"trainer\.device_stats"):
        bind(TrainerConfig, {"device_stats": "sometimes"}, where="trainer")
