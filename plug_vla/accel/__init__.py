"""Fast paths: the generic one for any policy (``generic.py``, configured by the recipe's ``accel:``
section, ``config.py``) and the tuned ones for specific compositions (static shapes, fused weights,
compile, CUDA graphs)."""
