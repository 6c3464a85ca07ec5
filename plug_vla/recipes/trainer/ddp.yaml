# Lightning DDP over every visible GPU of one host (NCCL), bf16 mixed precision
accelerator: gpu
devices: -1
precision: bf16-mixed
gradient_clip_val: 1.0
log_every_n_steps: 10
strategy:
  name: ddp
  find_unused_parameters: auto  # on only if a probe step finds parameters without a gradient
