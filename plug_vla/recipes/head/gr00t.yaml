# GR00T N1.x DiT flow head with per-embodiment encoders/decoder
name: gr00t
horizon: ${horizon}
preset: demo  # the README demo size on a 2-core CPU; recipes name their own preset
