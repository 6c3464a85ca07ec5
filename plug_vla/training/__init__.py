"""Training: the Lightning run of a composed policy (``train``), its callbacks, checkpoints and
distributed strategies."""
