# @package _global_
# Embodied-R1.5-VLA + OFT on the single LIBERO-Goal suite: seeds/000's small-GPU smoke run (1 GPU)
#
# seeds/000 "For a small GPU run, reduce scope": data_mix libero_goal, per_device_batch_size 2,
# max_train_steps 10000, save_interval 2000; "Fine-tune one suite: 1-2 GPUs with 24GB each, small
# batch, gradient accumulation". "This is not a SOTA recipe. It is a smoke test". Everything else
# is libero/er15_oft. Note: full fine-tuning of an 8B backbone does not fit a 24 GB card with
# AdamW; freeze the backbone (backbone.freeze=['vlm.*']) or use LoRA (backbone.lora={r: 16}) there.
defaults:
  - /libero/er15_oft
  - override /data: libero_goal
  - override /trainer: h100
  - _self_

data:
  batch_size: 2

trainer:
  max_steps: 10000
  checkpoint_every_n_steps: 2000
  # seeds/000 names gradient accumulation without a number: raise this to keep a larger effective batch
  accumulate_grad_batches: 1
  strategy: auto
