# 8 GPUs of one host with FSDP, gradients and optimizer state sharded (StarVLA launches ZeRO-2)
defaults:
  - fsdp
  - _self_
devices: 8
strategy:
  # seeds/000: "The script wraps accelerate launch with DeepSpeed ZeRO-2". SHARD_GRAD_OP is FSDP's
  # ZeRO-2 (gradients + optimizer state sharded, parameters whole on each GPU); Lightning's DeepSpeed
  # strategy needs the deepspeed package, which plug_vla does not install.
  sharding_strategy: SHARD_GRAD_OP
