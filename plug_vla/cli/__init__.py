"""The top floor: the ``plug-vla`` command (``main``) and the README's ``demo``."""

from plug_vla.cli.main import main

__all__ = ["main"]
