# Two CPU processes with Lightning DDP over gloo: tests distributed code paths without a GPU
accelerator: cpu
devices: 2
precision: 32-true
gradient_clip_val: 1.0
log_every_n_steps: 10
checkpoint_every_n_steps: 0
strategy:
  name: ddp
  process_group_backend: gloo
  timeout_s: 600  # a rank stuck past this at a collective fails the run instead of hanging it
