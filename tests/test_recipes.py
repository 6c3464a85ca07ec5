"""Every recipe, built-in and plugin: validated, then trained for 2 steps and run once, through the CLI.

The recipe list is discovered (``plug-vla recipes`` plus the plugin packages in plugins/), so a new
recipe is covered the moment it exists, and a recipe whose components have no tiny overrides below
fails loudly instead of being skipped. Tiny overrides change sizes and devices only: tiny configs
of the same architecture classes, the recipe's own head pattern, small images, CPU, 2 steps.
Backbone, head, embodiment, the data mixture and its weights, VLM co-training, optimizer and
schedule stay the recipe's (the test checks the saved policy says so).

Data: libero_franka recipes train on an episode of our LIBERO scripted expert (lerobot's writer);
the real-robot recipes on synthetic values in their schema: plumbing only, their losses and
action errors say nothing about quality. Recipes with a sim run one closed-loop episode
(``plug-vla eval``); the others one offline chunk per frame (``plug-vla predict``).
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from plug_vla.compose.recipes import GROUPS, compose_recipe, list_recipes, resolve
from tests.conftest import PLUGINS, run_cli

SITES = {"plug_vla_example": "site_example"}  # plugin project in plugins/ -> its installed-site fixture
TINY_IMAGE = {"libero_franka": 32}  # the expert dataset's camera size; synthetic data uses 16
SYNTH_IMAGE = 16


def discovered() -> list[tuple[str, str | None]]:
    """(recipe, plugin project or None) for every recipe of this repo and its plugin packages."""
    out = {r.name: None for r in list_recipes()}
    for root in sorted(PLUGINS.glob("*/*/recipes")):
        if "build" in root.parts:
            continue
        for p in sorted(root.rglob("*.yaml")):
            rel = p.relative_to(root)
            if rel.parts[0] not in GROUPS:
                out.setdefault(str(rel.with_suffix("")), root.parts[-3])
    return sorted(out.items())


RECIPES = discovered()
IDS = [name for name, _ in RECIPES]


def _site(request: pytest.FixtureRequest, plugin: str | None) -> Path | None:
    return None if plugin is None else request.getfixturevalue(SITES[plugin])


@contextlib.contextmanager
def _environ(env: dict[str, str], cwd: Path | None = None) -> Iterator[None]:
    """In-process composition sees the same environment (and working directory) as the CLI runs."""
    old, here = {k: os.environ.get(k) for k in env}, os.getcwd()
    os.environ.update(env)
    if cwd is not None:
        os.chdir(cwd)
    try:
        yield
    finally:
        os.chdir(here)
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _composed(name: str, plugin: str | None, site: Path | None, env: dict[str, str]) -> dict[str, Any]:
    """The resolved recipe, with the recipe's env-relative paths under ``env``."""
    if plugin is None:
        with _environ(env):
            return resolve(compose_recipe(name))
    code = (
        "import json; from plug_vla.compose.recipes import compose_recipe, resolve; "
        f"print(json.dumps(resolve(compose_recipe({name!r}))))"
    )
    from tests.conftest import run_py

    r = run_py(code, site=site, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


# -- tiny overrides: sizes only ------------------------------------------------------------------
def tiny_overrides(cfg: dict[str, Any]) -> list[str]:
    bb, head, emb = cfg["backbone"]["name"], cfg["head"]["name"], cfg["embodiment"]["name"]
    backbone = {
        "qwen3_vl": ["backbone.pretrained=null", "backbone.preset=tiny", "backbone.image_size=16"],
        "smolvlm": ["backbone.pretrained=null", "backbone.preset=tiny", "backbone.image_size=32"],
        "timm": ["backbone.preset=tiny"],
    }
    heads = {
        "oft": ["head.preset=tiny"],
        "flow": ["head.width=32", "head.depth=2", "head.heads=2", "head.head_dim=16", "head.mlp_dim=64"],
        "gr00t": ["head.heads=2", "head.head_dim=16", "head.depth=2", "head.hidden=32"],
        "pooled_mlp": ["head.hidden=32"],
    }
    if bb not in backbone:
        pytest.fail(f"no tiny overrides for backbone {bb!r}: add them to tests/test_recipes.py")
    out = list(backbone[bb])
    if head == "fast":
        # FAST ids live in the LM's vocabulary tail: the tiny LM gets room for the tiny tokenizer's ids
        out += ["head.vocab_size=320"] + (
            ["backbone.config={text_config:{vocab_size:1024}}", "backbone.lm_reserved_tail=128"]
            if bb != "timm"
            else []
        )
    elif head in heads:
        out += heads[head]
        if head == "flow" and _bound("head", cfg).pattern in ("smolvla", "g0tiny"):
            out.append("head.kv_heads=2")  # the tiny SmolVLM LM's K/V heads
        if bb == "smolvlm" and cfg["backbone"].get("layers"):
            out.append("backbone.layers=2")  # G0Tiny keeps 16 of SmolVLM2's layers; the tiny LM has 2
    else:
        pytest.fail(f"no tiny overrides for head {head!r}: add them to tests/test_recipes.py")
    if emb != "demo_arm":  # the MuJoCo demo data keeps its 96 px cameras
        size = TINY_IMAGE.get(emb, SYNTH_IMAGE)
        cams = ",".join(f"{c.name}:[3,{size},{size}]" for c in _embodiment(cfg).cameras())
        out.append(f"embodiment.image_shapes={{{cams}}}")
    return out


def _bound(kind: str, cfg: dict[str, Any]) -> Any:
    """The component's typed config, or None for a plugin component this process has not installed."""
    from plug_vla.compose.components import select
    from plug_vla.core.registry import REGISTRIES

    if cfg[kind]["name"] not in REGISTRIES[kind + "s"]:
        return None
    return select(kind, REGISTRIES[kind + "s"], cfg[kind]).config


def _embodiment(cfg: dict[str, Any], shapes: dict[str, list[int]] | None = None) -> Any:
    from plug_vla.compose.components import select
    from plug_vla.core.registry import EMBODIMENTS

    node = dict(cfg["embodiment"])
    if shapes is not None:
        node["image_shapes"] = shapes
    sel = select("embodiment", EMBODIMENTS, node)
    return sel.cls(sel.config)


CPU = [
    "trainer.accelerator=cpu",
    "trainer.devices=1",
    "trainer.strategy=auto",
    "trainer.max_steps=2",
    "trainer.enable_progress_bar=false",
    "data.num_workers=0",
    "data.batch_size=4",
]


# -- data in each recipe's schema ---------------------------------------------------------------
@pytest.fixture(scope="session")
def schema_dataset(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    """Embodiment name -> a small LeRobot dataset in its schema: expert data where a simulator of it
    exists, otherwise synthetic values (plumbing only). Cached per embodiment for the session."""
    cache: dict[str, Path] = {}

    def get(cfg: dict[str, Any]) -> Path:
        name = cfg["embodiment"]["name"]
        if name == "demo_arm":
            return request.getfixturevalue("tiny_demo_dataset")
        if name == "libero_franka":
            return request.getfixturevalue("libero_expert_dataset")
        key = json.dumps(cfg["embodiment"], sort_keys=True)
        if key not in cache:
            from plug_vla.data.synthetic import write_synthetic_dataset

            emb = _embodiment(
                cfg, {c.name: [3, SYNTH_IMAGE, SYNTH_IMAGE] for c in _embodiment(cfg).cameras()}
            )
            root = tmp_path_factory.mktemp(f"synthetic_{name}") / "ds"
            # 40-frame episodes: every step of a 32-step chunk gets real (unpadded) stats
            cache[key] = write_synthetic_dataset(emb, root, episodes=3, frames=40)
        return cache[key]

    return get


@pytest.fixture(scope="session")
def vlm_pairs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four image+question+answer rows (JSONL) for the recipes that co-train on VLM data."""
    import torch
    from torchvision.io import write_png

    d = tmp_path_factory.mktemp("vlm_pairs")
    g = torch.Generator().manual_seed(0)
    rows = []
    for i in range(4):
        write_png(torch.randint(0, 255, (3, 20, 24), dtype=torch.uint8, generator=g), str(d / f"im{i}.png"))
        rows.append(
            {
                "image": f"im{i}.png",
                "prompt": f"what is in picture {i}?",
                "answer": ["a cube", "a bowl"][i % 2],
            }
        )
    (d / "pairs.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    return d / "pairs.jsonl"


def _place_data(cfg: dict[str, Any], dataset: Path, data_dir: Path) -> list[str]:
    """Put the dataset where the recipe expects its data (a link per dataset of a mixture, so the
    mixture stays the recipe's); recipes whose data lives elsewhere get a data.datasets override."""
    roots = [Path(d["root"]) for d in cfg["data"]["datasets"]]
    if roots and all(r.is_relative_to(data_dir) for r in roots):
        for r in roots:
            r.parent.mkdir(parents=True, exist_ok=True)
            r.symlink_to(dataset, target_is_directory=True)
        return []
    return [f"++data.datasets=[{{root: '{dataset}', repo_id: local/test}}]"]


# -- tests ----------------------------------------------------------------------------------------
def test_recipes_lists_builtin_and_plugin_recipes(site_example: Path) -> None:
    r = run_cli("recipes", site=site_example)
    assert r.returncode == 0, r.stderr
    listed = {line.split()[0] for line in r.stdout.splitlines() if line.strip()}
    assert set(IDS) <= listed, set(IDS) - listed
    assert "example/pick_pooled" in listed
    for name in (
        "libero/er15_oft",
        "libero/er15_fast",
        "libero/er15_flow",
        "libero/er15_gr00t",
        "libero/libero_goal",
        "real/g0tiny_r1pro",
        "real/g0tiny_single_arm",
    ):
        assert name in listed


@pytest.mark.parametrize(("name", "plugin"), RECIPES, ids=IDS)
def test_validate(name: str, plugin: str | None, request: pytest.FixtureRequest, tmp_path: Path) -> None:
    """Every component resolved and every argument bound, no weights built; whatever the recipe
    expects on disk is reported missing with its fetch hint (nothing is there in tmp_path)."""
    site = _site(request, plugin)
    env = {"PLUG_VLA_DATA": str(tmp_path / "data"), "PLUG_VLA_MODELS": str(tmp_path / "models")}
    r = run_cli("validate", name, site=site, env=env, cwd=tmp_path) if plugin else None
    if r is not None:
        assert r.returncode == 0, r.stderr
        lines = r.stdout.splitlines()
    else:
        from plug_vla.training.validate import validate_recipe

        with _environ(env, cwd=tmp_path):  # relative recipe paths (demo/pick's outputs/...) find nothing
            lines = validate_recipe(resolve(compose_recipe(name)))
    text = "\n".join(lines)
    for kind in ("embodiment", "backbone", "head"):
        assert any(line.startswith(kind) and line.endswith("ok") for line in lines), text
    cfg = _composed(name, plugin, site, env)
    missing = [line for line in lines if line.startswith("missing")]
    wanted = [d["root"] for d in cfg["data"]["datasets"]]
    wanted += [cfg["backbone"][k] for k in ("pretrained",) if cfg["backbone"].get(k)]
    assert len(missing) == len(wanted), text
    for path in wanted:
        assert any(path in m for m in missing), (path, text)
    for d in cfg["data"]["datasets"]:  # a recipe's fetch hint reaches the user, with the path filled in
        if d.get("fetch"):
            assert any(d["root"] in m and "Fetch it:" in m and "{path}" not in m for m in missing), text


def test_missing_inputs_fail_training_with_what_to_fetch(tmp_path: Path) -> None:
    env = {"PLUG_VLA_DATA": str(tmp_path / "data"), "PLUG_VLA_MODELS": str(tmp_path / "models")}
    r = run_cli("train", "libero/er15_oft", f"run.dir='{tmp_path / 'run'}'", env=env)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "5 inputs of the recipe are missing" in r.stderr
    assert (
        f"huggingface-cli download IffYuan/Embodied-R1.5 --local-dir {tmp_path / 'models'}/Embodied-R1.5"
        in r.stderr
    )
    for suite in ("libero_spatial", "libero_object", "libero_goal", "libero_10"):
        name = f"{suite}_no_noops_1.0.0_lerobot"
        assert (
            f"hf download IPEC-COMMUNITY/{name} --repo-type dataset --local-dir "
            f"{tmp_path / 'data'}/LEROBOT_LIBERO_DATA/{name}" in r.stderr
        )
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(("name", "plugin"), RECIPES, ids=IDS)
def test_train_two_steps_and_infer_once(
    name: str,
    plugin: str | None,
    request: pytest.FixtureRequest,
    schema_dataset,
    vlm_pairs: Path,
    tmp_path: Path,
) -> None:
    site = _site(request, plugin)
    env = {"PLUG_VLA_DATA": str(tmp_path / "data"), "PLUG_VLA_MODELS": str(tmp_path / "models")}
    cfg = _composed(name, plugin, site, env)
    dataset = schema_dataset(cfg)
    args = [
        *tiny_overrides(cfg),
        *CPU,
        *_place_data(cfg, dataset, tmp_path / "data"),
        f"++run.dir='{tmp_path / 'run'}'",
    ]
    cotrain = "vlm" in (cfg.get("data") or {})
    if cotrain:  # the recipe co-trains when VLM data is given: give it
        args += [f"data.vlm.path='{vlm_pairs}'", "data.vlm.image_size=[16,16]", "data.vlm.batch_size=2"]
    r = run_cli("train", name, *args, site=site, env=env)
    assert r.returncode == 0, r.stderr[-4000:]
    run = tmp_path / "run"
    result = json.loads((run / "result.json").read_text())
    assert result["steps"] == 2
    saved = json.loads((run / "policy" / "config.json").read_text())
    for kind in ("backbone", "head", "embodiment"):  # the recipe's components, not stand-ins
        assert saved[kind]["name"] == cfg[kind]["name"], kind
    head_cfg = _bound("head", cfg)
    assert saved["head"]["horizon"] == (head_cfg.horizon if head_cfg else cfg["head"]["horizon"])
    for key in ("attend", "pattern"):  # the recipe's attention structure survives the tiny sizes
        if hasattr(head_cfg, key):
            assert saved["head"][key] == getattr(head_cfg, key), key
    if not any(a.startswith("++data.datasets") for a in args):  # the recipe's own mixture and weights
        mix = [(d["repo_id"], d.get("weight", 1.0)) for d in saved["recipe"]["data"]["datasets"]]
        assert mix == [(d["repo_id"], d.get("weight", 1.0)) for d in cfg["data"]["datasets"]]
    assert saved["optim"]["lr"] == pytest.approx((cfg.get("optim") or {}).get("lr", saved["optim"]["lr"]))
    with open(run / "logs" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    losses = [float(x["train/loss"]) for x in rows if x.get("train/loss")]
    assert losses and all(v == v for v in losses)
    if cotrain:
        vlm = [float(x["train/vlm_loss"]) for x in rows if x.get("train/vlm_loss")]
        assert vlm and all(v > 0 for v in vlm)

    # one inference from the saved policy directory
    policy = run / "policy"
    sim = (cfg.get("sim") or {}).get("name")
    if sim is not None:
        extra = {
            "libero": ["task_ids=[8]", "max_steps=3", f"image_size={TINY_IMAGE['libero_franka']}"],
            "mujoco": ["max_steps=5"],
        }[sim]
        r = run_cli(
            "eval",
            str(policy),
            f"sim={sim}",
            "episodes=1",
            "video=0",
            f"out={tmp_path / 'eval'}",
            *extra,
            site=site,
            env=env,
        )
        assert r.returncode == 0, r.stderr[-4000:]
        # LIBERO writes <out>/<suite>/<checkpoint>/ (one suite here), the other sims <out>/ itself
        (where,) = (tmp_path / "eval").rglob("summary.json")
        if sim == "libero":
            assert where.parent == tmp_path / "eval" / "libero_goal" / "policy", where
        summary = json.loads(where.read_text())
        assert summary["n"] == 1
    else:
        r = run_cli("predict", str(policy), str(dataset), "--frames", "2", site=site, env=env)
        assert r.returncode == 0, r.stderr[-4000:]
        out = json.loads(r.stdout[r.stdout.index("{") :])
        emb = _embodiment(cfg)
        assert out["action_shape"] == [2, saved["head"]["horizon"], emb.raw_action_dim]
        assert out["finite"]
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        n_tasks = LeRobotDatasetMetadata("local/x", root=str(dataset)).total_tasks
        other = out.get("l1_normalized_other_instruction")  # the same frames told another task
        assert (other is not None) == (n_tasks >= 2) and (other is None or np.isfinite(other)), (n_tasks, out)


def test_epoch_based_schedule_spans_the_whole_run(tiny_demo_dataset: Path, tmp_path: Path) -> None:
    """The G0Tiny recipes train by epochs (max_steps -1): the cosine schedule must span epochs x
    batches, not end after one step."""
    import math

    run = tmp_path / "run"
    r = run_cli(
        "train",
        "demo/pick",
        f"++data.datasets=[{{root: '{tiny_demo_dataset}', repo_id: local/demo_pick}}]",
        f"++run.dir='{run}'",
        "backbone.preset=tiny",
        "trainer.max_steps=-1",
        "++trainer.max_epochs=1",
        "++data.samples_per_epoch=32",
        "data.batch_size=8",
        "optim.warmup_steps=0",
        "trainer.log_every_n_steps=1",
        "trainer.enable_progress_bar=false",
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads((run / "result.json").read_text())["steps"] == 4
    with open(run / "logs" / "metrics.csv") as f:
        lrs = {
            int(row["step"]): float(row["lr-AdamW/head"])
            for row in csv.DictReader(f)
            if row.get("lr-AdamW/head")
        }
    total, lr, floor = 4, 1e-3, 0.1  # demo/pick: lr 1e-3, OptimConfig.min_lr_ratio 0.1

    def want(step: int) -> float:
        return lr * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, step / total))))

    assert len(lrs) >= 3, lrs
    for step, got in lrs.items():
        assert got == pytest.approx(want(step), rel=1e-5), (step, got, want(step))


def test_a_copied_recipe_still_finds_what_it_inherits(tmp_path: Path) -> None:
    """`plug-vla cp` of a variant: its defaults (/libero/er15_oft, the shared groups) still resolve."""
    from plug_vla.compose.recipes import copy_recipe

    dest = copy_recipe("libero/er15_fast", tmp_path)
    cfg = resolve(compose_recipe(str(dest), ["head.vocab_size=512"]))
    assert cfg["head"]["name"] == "fast" and cfg["head"]["vocab_size"] == 512
    assert cfg["optim"]["lr"] == 2.5e-5 and len(cfg["data"]["datasets"]) == 4
