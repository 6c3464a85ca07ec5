"""The built-in recipes: Hydra YAMLs carried in the wheel as package data.

The ``plug_vla.recipes`` entry point names :func:`recipes_dir`, as a third-party package names its
own folder; ``plug_vla.compose.recipes`` composes them.
"""

from __future__ import annotations

from pathlib import Path


def recipes_dir() -> Path:
    """This folder: the recipes (``demo/pick``, ...) and the shared groups (backbone/, head/, ...)."""
    return Path(__file__).resolve().parent
