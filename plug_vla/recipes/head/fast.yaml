# FAST: DCT + BPE action tokens, decoded autoregressively (by the backbone's LM when it has one)
name: fast
horizon: ${horizon}
preset: demo  # the README demo size on a 2-core CPU; recipes name their own preset
