# Lightning FSDP over every visible GPU of one host (NCCL), bf16 mixed precision, sharded checkpoints
accelerator: gpu
devices: -1
precision: bf16-mixed
gradient_clip_val: 1.0
log_every_n_steps: 10
strategy:
  name: fsdp
  sharding_strategy: FULL_SHARD  # parameters, gradients and optimizer state sharded (ZeRO-3-like)
  state_dict_type: sharded       # each rank writes its shard; no full gather at checkpoint time
  # auto_wrap: [<import path of the backbone's layer class>, ...]  set by the recipe (e.g. libero/er15_oft)
