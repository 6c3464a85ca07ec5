"""Composition: a recipe composed (``recipes``), its components looked up and bound (``build``), and
the one LightningModule they make (``policy``). Above the components, below training and serving."""
