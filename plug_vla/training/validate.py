"""The recipe checks ``plug-vla validate`` and ``plug-vla train`` share, building no weights.

``check_recipe`` is the one place both commands go through: every top-level key known, every
component resolved and its arguments bound (the embodiment built: its declarations checked), the
optimizer and the trainer / data / eval / run / init sections bound, the distributed strategy
object built, cross-section rules (data.horizon, VLM co-training, EMA decay), and, for in-training
sim evaluation, the simulator's observation keys against the embodiment's. ``validate_recipe``
prints what it checked and lists missing inputs; ``train.prepare`` raises on the first problem
and then opens the data. It sits in training because the sections it binds are the training run's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from plug_vla.compose.components import Selected, plain, select
from plug_vla.compose.policy import OptimConfig
from plug_vla.core.config import ConfigError, bind
from plug_vla.core.registry import BACKBONES, EMBODIMENTS, HEADS, SIMS, did_you_mean
from plug_vla.training.init import InitSource, read_init
from plug_vla.training.strategies import make_strategy
from plug_vla.training.train import KNOWN_KEYS, SECTIONS


@dataclass
class Checked:
    """What ``check_recipe`` resolved: enough for ``train.prepare`` to go on without binding again."""

    cfg: dict[str, Any]
    sections: dict[str, Any]  # data / trainer / eval / run / init, bound
    optim: OptimConfig
    selected: dict[str, Selected]  # embodiment / backbone / head (and sim when the recipe has one)
    embodiment: Any  # built from its config (declarations checked), no stats yet
    strategy: Any
    init: InitSource | None


def _section_fields() -> dict[str, list[str]]:
    out = {k: [f.name for f in dataclasses.fields(cls)] for k, cls in SECTIONS.items()}
    out["optim"] = [f.name for f in dataclasses.fields(OptimConfig)]
    return out


def check_top_level(cfg: Mapping[str, Any]) -> None:
    """An unknown top-level key names itself and the key it was probably meant to be: the section
    holding a field of that name (``model.batch_size`` -> ``data.batch_size``), else the closest key."""
    for k, v in cfg.items():
        if k in KNOWN_KEYS:
            continue
        subs = list(v) if isinstance(v, Mapping) else []
        where = f"{k}.{subs[0]}" if len(subs) == 1 else k
        hint = ""
        for sub in subs:
            homes = [s for s, names in _section_fields().items() if sub in names]
            if homes:
                hint = f" Did you mean {homes[0]}.{sub}?"
                break
        hint = hint or did_you_mean(k, list(KNOWN_KEYS))
        raise ConfigError(
            f"{where}: unknown top-level recipe key {k!r}.{hint} Top-level keys: {', '.join(KNOWN_KEYS)}"
        )


def sim_observation_problems(embodiment: Any, features: Mapping[str, Any], sim_name: str) -> list[str]:
    """The embodiment's camera / state / action keys the simulator does not provide (or provides
    in another shape), from the sim's LeRobot features: what the first evaluation would die on."""
    out = []
    have = sorted(features)
    derived = set(embodiment.derived_keys())
    cams = [k for k, ft in features.items() if ft.get("dtype") in ("video", "image")]
    for c in embodiment.cameras():
        if c.key not in features:
            if not (c.optional or getattr(embodiment.config, "allow_missing_cameras", False)):
                out.append(
                    f"camera key {c.key!r} (slot {c.name!r}): sim {sim_name!r} does not provide it "
                    f"(its cameras: {cams})"
                )
            continue
        shp = tuple(int(x) for x in features[c.key].get("shape", ()))
        chw = (shp[2], shp[0], shp[1]) if len(shp) == 3 else shp
        if chw != tuple(c.shape):
            out.append(
                f"camera key {c.key!r} (slot {c.name!r}): sim {sim_name!r} renders (C, H, W) {chw}, "
                f"the embodiment declares {tuple(c.shape)} (set sim.image_size or the camera shape)"
            )
    for vk in embodiment.state_keys():
        if vk.key in derived:
            continue
        if vk.key not in features:
            out.append(f"state key {vk.key!r}: sim {sim_name!r} does not provide it (its keys: {have})")
            continue
        width = int(features[vk.key].get("shape", (1,))[0])
        if width < vk.start + vk.dim:
            out.append(
                f"state key {vk.slice_name}: sim {sim_name!r} provides {width} dims, the embodiment "
                f"reads [{vk.start}:{vk.start + vk.dim}]"
            )
    if "action" in features:
        width = int(features["action"].get("shape", (0,))[0])
        if width != embodiment.raw_action_dim:
            out.append(
                f"action: sim {sim_name!r} takes {width} dims, the embodiment emits "
                f"{embodiment.raw_action_dim}"
            )
    return out


def check_sim_eval(cfg: Mapping[str, Any], eval_cfg: Any, embodiment: Any) -> Selected | None:
    """In-training evaluation (eval.every_n_steps > 0): a sim node, and a simulator that emits every
    key the embodiment reads. The simulator is built (no episode run) to read its features."""
    node = cfg.get("sim")
    if eval_cfg.every_n_steps <= 0:
        return select("sim", SIMS, node) if node else None
    if not node:
        raise ConfigError(
            "eval.every_n_steps > 0 needs a sim: node (sim=<name>), or set eval.every_n_steps=0"
        )
    sel = select("sim", SIMS, node)
    env = sel.cls(sel.config)
    try:
        features = env.lerobot_features()
    finally:
        env.close()
    bad = sim_observation_problems(embodiment, features, sel.name)
    if bad:
        raise ConfigError(
            f"eval.every_n_steps={eval_cfg.every_n_steps}: sim {sel.name!r} cannot feed embodiment "
            f"{embodiment.name} (the first in-training evaluation would fail):\n  "
            + "\n  ".join(bad)
            + "\nFix the embodiment's keys, pick a sim that emits them, or set eval.every_n_steps=0"
        )
    return sel


def check_recipe(cfg: Mapping[str, Any]) -> Checked:
    """Every check that needs no dataset and no weights, in the order a user fixes them."""
    cfg = plain(cfg)
    check_top_level(cfg)
    sections = {key: bind(cls, cfg.get(key) or {}, where=key) for key, cls in SECTIONS.items()}
    data, trainer = sections["data"], sections["trainer"]
    if not data.datasets:
        raise ConfigError("data.datasets: no dataset given (data.datasets=[{root: ..., repo_id: ...}])")
    selected = {kind: select(kind, reg, cfg.get(kind)) for kind, reg in _KINDS}
    optim = bind(OptimConfig, cfg.get("optim") or {}, where="optim")
    source = read_init(sections["init"], selected)  # manifest and component names of init.policy
    strategy = make_strategy(trainer.strategy)  # the Lightning strategy object (no process group yet)
    kind = trainer.strategy.get("name") if isinstance(trainer.strategy, dict) else str(trainer.strategy)
    if trainer.accelerator == "cpu" and str(kind).startswith(("fsdp", "deepspeed")):
        raise ConfigError(
            f"trainer.strategy: Lightning runs {kind} on GPUs only (trainer.accelerator is cpu); "
            "use trainer=cpu_ddp for several CPU processes"
        )
    if trainer.ema_decay is not None and not 0.0 < trainer.ema_decay < 1.0:
        raise ConfigError(f"trainer.ema_decay must be in (0, 1), got {trainer.ema_decay}")
    bb = selected["backbone"]
    if data.vlm is not None and data.vlm.path is not None and not bb.cls.has_language_model:
        raise ConfigError(
            f"data.vlm: backbone {bb.name!r} has no language model to co-train on image+text data"
        )
    horizon = int(getattr(selected["head"].config, "horizon", cfg.get("horizon", 1)))
    if data.horizon is None:
        data.horizon = horizon
    elif data.horizon != horizon:
        raise ConfigError(f"data.horizon {data.horizon} != head.horizon {horizon}")
    emb = selected["embodiment"]
    embodiment = emb.cls(emb.config)  # declarations (camera shapes in (C, H, W), slices) checked here
    sim = check_sim_eval(cfg, sections["eval"], embodiment)
    if sim is not None:
        selected["sim"] = sim
    return Checked(cfg, sections, optim, selected, embodiment, strategy, source)


_KINDS = (("embodiment", EMBODIMENTS), ("backbone", BACKBONES), ("head", HEADS))


def validate_recipe(cfg: Mapping[str, Any]) -> list[str]:
    """``plug-vla validate``: ``check_recipe`` (raises on the first problem), then what it checked,
    the dataset keys and shapes of every dataset on disk (metadata only), and every missing input."""
    from plug_vla.training.init import describe as describe_init
    from plug_vla.training.strategies import strategy_kwargs
    from plug_vla.training.train import missing_inputs, preflight

    c = check_recipe(cfg)
    lines = []
    for kind, reg in _KINDS:
        sel = c.selected[kind]
        entry = reg.entry(sel.name)
        lines.append(
            f"{kind:<11} {sel.name:<18} {entry.dist} {entry.version}  {type(sel.config).__name__} ok"
        )
    lines.append("optim       bound ok")
    lines.append(f"{'/'.join(SECTIONS)}  bound ok")
    if c.init is not None:
        lines += describe_init(c.init, c.sections["init"])
    strategy = c.sections["trainer"].strategy
    if isinstance(strategy, Mapping):
        name, kw = strategy_kwargs(strategy)
        lines.append(
            f"strategy    {name:<18} {type(c.strategy).__name__} ({', '.join(sorted(kw)) or 'defaults'}) ok"
        )
    if "sim" in c.selected:
        sim = c.selected["sim"]
        fed = (
            " (in-training eval: every key it emits checked)" if c.sections["eval"].every_n_steps > 0 else ""
        )
        lines.append(f"sim         {sim.name:<18} {type(sim.config).__name__} ok{fed}")
    data = c.sections["data"]
    missing = missing_inputs(c.cfg, data)
    for m in missing:
        lines.append(f"missing     {m}")
    if not missing:
        lines.append("inputs      every dataset and pretrained folder is on disk")
    present = [s for s in data.datasets if (Path(s.root) / "meta" / "info.json").exists()]
    if present:  # keys and shapes against the embodiment, as train's preflight reads them
        preflight(dataclasses.replace(data, datasets=present), c.embodiment)
        lines.append(f"datasets    keys and shapes fit {c.embodiment.name} ({len(present)} on disk)")
    return lines
