"""Fast paths for specific policy compositions (static shapes, fused weights, compile, CUDA graphs)."""
