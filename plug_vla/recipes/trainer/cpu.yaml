# CPU training: float32, no checkpoints until the end
max_steps: 1500
accelerator: cpu
devices: 1
precision: 32-true
gradient_clip_val: 1.0
log_every_n_steps: 10
checkpoint_every_n_steps: 0
