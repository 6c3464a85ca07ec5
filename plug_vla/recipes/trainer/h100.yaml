# One GPU (H100 class), bf16 mixed precision
accelerator: gpu
devices: 1
precision: bf16-mixed
gradient_clip_val: 1.0
log_every_n_steps: 10
