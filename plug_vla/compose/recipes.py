"""Recipes: Hydra configs that pick components by registry name.

Every distribution may ship a recipe folder through the ``plug_vla.recipes`` entry point (a
callable returning a directory). A recipe's name is its path in that folder without ``.yaml``
(``demo/pick``). Config groups shared by all recipes: backbone/, head/, embodiment/, trainer/,
sim/, data/. A component selector (``head=flow``) whose group has no YAML of that name but whose
registry has the component falls back to ``{name: flow}`` so plugins work without shipping YAML.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf, open_dict

from plug_vla.core.config import ConfigError
from plug_vla.core.registry import RECIPES, REGISTRIES, did_you_mean

GROUPS = ("backbone", "head", "embodiment", "trainer", "sim", "data")
SELECTORS = {"backbone": "backbones", "head": "heads", "embodiment": "embodiments", "sim": "sims"}


@dataclass(frozen=True)
class RecipeInfo:
    name: str
    path: Path
    root: Path
    dist: str
    summary: str


def recipe_roots() -> list[tuple[str, Path]]:
    roots = []
    for entry in RECIPES.load_all():
        if entry.error is not None or entry.obj is None:
            continue
        d = Path(entry.obj() if callable(entry.obj) else entry.obj)
        roots.append((entry.dist, d))
    return roots


def _summary(path: Path) -> str:
    for line in path.read_text().splitlines():
        s = line.strip()
        if s.startswith("#") and not s.startswith("# @"):
            return s.lstrip("# ").strip()
    return ""


def list_recipes() -> list[RecipeInfo]:
    out = []
    for dist, root in recipe_roots():
        for p in sorted(root.rglob("*.yaml")):
            rel = p.relative_to(root)
            if rel.parts[0] in GROUPS:
                continue
            out.append(RecipeInfo(str(rel.with_suffix("")), p, root, dist, _summary(p)))
    return out


def find_recipe(name: str) -> RecipeInfo:
    name = name.removesuffix(".yaml")
    recipes = list_recipes()
    for r in recipes:
        if r.name == name:
            return r
    p = Path(name)
    if p.suffix == "" and p.with_suffix(".yaml").exists():
        p = p.with_suffix(".yaml")
    if p.exists() and p.suffix == ".yaml":  # a copied recipe (plug-vla cp) given by path
        return RecipeInfo(str(p.with_suffix("").name), p.resolve(), p.resolve().parent, "<file>", _summary(p))
    names = [r.name for r in recipes]
    raise ConfigError(f"unknown recipe {name!r}.{did_you_mean(name, names)} Recipes: {', '.join(names)}")


def _group_options(group: str, roots: list[Path]) -> set[str]:
    opts = set()
    for r in roots:
        d = r / group
        if d.is_dir():
            opts |= {p.stem for p in d.glob("*.yaml")}
    return opts


def compose_recipe(name: str, overrides: list[str] | None = None) -> DictConfig:
    """Compose a recipe with Hydra's compose API; selectors are checked against the registries first."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    info = find_recipe(name)
    roots = [info.root] + [r for _, r in recipe_roots() if r != info.root]
    overrides = list(overrides or [])
    hydra_ov, fallback, late = [], {}, []
    for ov in overrides:
        key, eq, val = ov.partition("=")
        if not eq:
            raise ConfigError(f"override {ov!r}: expected key=value")
        bare = key.lstrip("+~")
        if bare in SELECTORS and val not in _group_options(bare, roots):  # a group YAML wins (embodied_r15)
            reg = REGISTRIES[SELECTORS[bare]]
            if val not in reg:
                raise ConfigError(
                    f"{bare}={val}: unknown {bare} {val!r}.{did_you_mean(val, reg.names())} "
                    f"Available: {', '.join(reg.names())}"
                )
            fallback[bare] = val
            continue
        hydra_ov.append(ov)
    for ov in list(hydra_ov):  # keys under a fallback component are applied after composition
        key = ov.partition("=")[0].lstrip("+")
        if key.split(".")[0] in fallback:
            hydra_ov.remove(ov)
            late.append(ov)
    search = ",".join(f"file://{r}" for r in roots[1:])
    extra = [f"hydra.searchpath=[{search}]"] if search else []
    GlobalHydra.instance().clear()
    rel = str(info.path.relative_to(info.root).with_suffix(""))
    selectors = [ov for ov in hydra_ov if ov.partition("=")[0].lstrip("+~") in GROUPS]  # trainer=cpu_ddp too
    try:
        with initialize_config_dir(config_dir=str(info.root), version_base=None):
            # Pass 1 fixes the component choices; keys that the composed recipe lacks are then
            # added with "++" so that a typo reaches the typed binder, whose error names the key
            # and suggests the right one (Hydra's struct error would only say "use +key").
            base = compose(config_name=rel, overrides=selectors + extra)
            final = []
            for ov in hydra_ov:
                key = ov.partition("=")[0]
                if ov in selectors or key.startswith(("+", "~", "hydra.")):
                    final.append(ov)
                elif OmegaConf.select(base, key, default="__missing__") == "__missing__":
                    final.append("++" + ov)
                else:
                    final.append(ov)
            cfg = compose(config_name=rel, overrides=final + extra)
    except Exception as e:  # Hydra's messages name the key; keep them, drop the traceback
        raise ConfigError(f"recipe {info.name}: {type(e).__name__}: {e}") from None
    finally:
        GlobalHydra.instance().clear()
    with open_dict(cfg):
        for kind, comp in fallback.items():
            node: dict[str, Any] = {"name": comp}
            if "horizon" in cfg and kind == "head":
                node["horizon"] = "${horizon}"
            cfg[kind] = node
        for ov in late:
            key, _, val = ov.partition("=")
            OmegaConf.update(
                cfg, key.lstrip("+"), OmegaConf.create({"v": _yaml_value(val)}).v, force_add=True
            )
        cfg["recipe_name"] = info.name
    return cfg


def _yaml_value(text: str) -> Any:
    import yaml

    return yaml.safe_load(text)


def resolve(cfg: DictConfig) -> dict[str, Any]:
    try:
        return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    except Exception as e:
        raise ConfigError(f"recipe interpolation failed: {e}") from None


def copy_recipe(name: str, dest: Path) -> Path:
    """``plug-vla cp``: copy a recipe for editing; composing it later still finds the shared groups."""
    info = find_recipe(name)
    dest = Path(dest)
    if dest.is_dir():
        dest = dest / info.path.name
    if dest.exists():
        raise FileExistsError(f"{dest} exists; not overwriting")
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(info.path, dest)
    return dest
