"""``init.policy``: ``plug-vla train real/g0tiny_r1pro`` starts from an imported tiny G0Tiny (the
GalaxeaVLA fixture through ``plug-vla import galaxea``): its weights at step 0, its statistics unless
``init.norm_stats=data``; a recipe that builds another network stops before training, naming the key."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch
from safetensors.torch import load_file

from plug_vla.core.config import ConfigError
from tests.conftest import REPO, run_cli

SRC = REPO / "tests" / "fixtures" / "galaxea" / "g0tiny_tiny"
SHAPES = {"head_rgb": [3, 45, 80], "left_wrist_rgb": [3, 60, 80], "right_wrist_rgb": [3, 60, 80]}
# the new data's cameras: H.264 needs even sides (the backbone resizes every frame to its 64 px input)
DATA_SHAPES = {"head_rgb": [3, 48, 80], "left_wrist_rgb": [3, 60, 80], "right_wrist_rgb": [3, 60, 80]}


@pytest.fixture(scope="module")
def g0tiny_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("g0tiny_init") / "policy"
    shapes = [f"--camera-shape={k}={','.join(map(str, v))}" for k, v in SHAPES.items()]
    res = run_cli("import", "galaxea", str(SRC), str(out), "--tokenizer", str(SRC / "tokenizer"), *shapes)
    assert res.returncode == 0, res.stderr[-4000:]
    return out


@pytest.fixture(scope="module")
def r1pro_data(g0tiny_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Synthetic R1 Pro data (plumbing values) in the imported embodiment's schema and camera sizes."""
    from plug_vla.compose.components import select
    from plug_vla.core.registry import EMBODIMENTS
    from plug_vla.data.synthetic import write_synthetic_dataset

    node = json.loads((g0tiny_dir / "config.json").read_text())["embodiment"]
    sel = select("embodiment", EMBODIMENTS, {**node, "image_shapes": DATA_SHAPES})
    root = tmp_path_factory.mktemp("r1pro_init") / "ds"
    return write_synthetic_dataset(sel.cls(sel.config), root, episodes=2, frames=40, seed=3)


def recipe(policy: Path, data: Path, run: Path, *extra: str) -> dict[str, Any]:
    """real/g0tiny_r1pro, 2 CPU steps at lr 0 (the weights stay the ones it started from), its
    components sized as the tiny import (the recipe's own sizes are G0Tiny's full 405M)."""
    from plug_vla.compose.recipes import compose_recipe, resolve

    cfg = resolve(
        compose_recipe(
            "real/g0tiny_r1pro",
            [
                "trainer.accelerator=cpu",
                "trainer.devices=1",
                "trainer.max_steps=2",
                "trainer.max_epochs=null",
                "trainer.precision=32-true",
                "trainer.enable_progress_bar=false",
                "trainer.check_val_every_n_epoch=null",
                "data.num_workers=0",
                "data.batch_size=2",
                "data.val_fraction=0",
                "optim.lr=0",
                "optim.warmup_steps=0",
                "optim.schedule=constant",
                f"++data.datasets=[{{root: '{data}', repo_id: local/r1pro}}]",
                f"++run.dir='{run}'",
                f"++init.policy='{policy}'",
                *extra,
            ],
        )
    )
    saved = json.loads((policy / "config.json").read_text())
    for kind in ("backbone", "head", "embodiment"):
        cfg[kind] = {**cfg[kind], **saved[kind]}
    cfg["backbone"]["tokenizer"] = str(SRC / "tokenizer")
    cfg["embodiment"]["image_shapes"] = DATA_SHAPES  # a camera size is no weight: the load still fits
    return cfg


def test_finetune_starts_from_the_imported_weights_and_stats(
    g0tiny_dir: Path, r1pro_data: Path, tmp_path: Path
) -> None:
    from plug_vla.training.train import train
    from plug_vla.training.validate import validate_recipe

    cfg = recipe(g0tiny_dir, r1pro_data, tmp_path / "run")
    assert any(line.startswith("init") and "manifest ok" in line for line in validate_recipe(cfg))
    result = train(cfg, quiet=True)
    assert result["steps"] == 2
    out = Path(result["policy_dir"])
    before, after = (
        load_file(str(g0tiny_dir / "model.safetensors")),
        load_file(str(out / "model.safetensors")),
    )
    assert before.keys() == after.keys()
    for k in before:  # lr 0: what was trained is exactly what was imported
        assert torch.equal(before[k], after[k]), k
    imported = json.loads((g0tiny_dir / "stats.json").read_text())
    assert json.loads((out / "stats.json").read_text()) == imported  # use_pretrained_norm_stats

    # init.norm_stats=data: the new data's statistics, as a data module computes them without init
    from plug_vla.compose.components import select
    from plug_vla.core.config import bind
    from plug_vla.core.registry import EMBODIMENTS
    from plug_vla.data.datamodule import DataConfig, VLADataModule

    cfg = recipe(g0tiny_dir, r1pro_data, tmp_path / "run_data", "++init.norm_stats=data")
    result = train(cfg, quiet=True)
    own = json.loads((Path(result["policy_dir"]) / "stats.json").read_text())
    sel = select("embodiment", EMBODIMENTS, cfg["embodiment"])
    emb = sel.cls(sel.config)
    dm = VLADataModule(bind(DataConfig, {**cfg["data"], "horizon": 32}, where="data"), emb)
    dm.setup()
    assert own == json.loads(emb.stats_json())
    assert own != imported


def test_a_recipe_of_another_network_stops_before_training(
    g0tiny_dir: Path, r1pro_data: Path, tmp_path: Path
) -> None:
    from plug_vla.training.train import prepare

    cfg = recipe(g0tiny_dir, r1pro_data, tmp_path / "run")
    cfg["head"] = {"name": "oft", "preset": "tiny", "horizon": 32}
    with pytest.raises(ConfigError, match=r"init.policy: head is 'oft' in the recipe but 'flow'"):
        prepare(cfg)
    cfg = recipe(g0tiny_dir, r1pro_data, tmp_path / "run", "head.width=8")
    cfg["head"]["width"] = 8
    with pytest.raises(ConfigError, match=r"head\.width: recipe 8, policy 6"):
        prepare(cfg)
    assert not (tmp_path / "run").exists()


def test_validate_names_the_component_a_starvla_import_differs_in(starvla_policy_dir: Path) -> None:
    """The LIBERO recipe's OFT head is plug_vla's `oft`; the StarVLA import's is `starvla_oft`:
    `plug-vla validate` says so (and what to set) without building a weight."""
    from plug_vla.compose.recipes import compose_recipe, resolve
    from plug_vla.training.validate import validate_recipe

    cfg = resolve(compose_recipe("libero/er15_oft", [f"++init.policy='{starvla_policy_dir}'"]))
    with pytest.raises(
        ConfigError, match=r"init.policy: head is 'oft' in the recipe but 'starvla_oft'.*head=starvla_oft"
    ):
        validate_recipe(cfg)
