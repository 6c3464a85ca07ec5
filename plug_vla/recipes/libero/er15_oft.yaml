# @package _global_
# Embodied-R1.5-VLA on LIBERO (libero_all): Qwen3-VL backbone + OFT head, StarVLA's QwenOFT recipe, 8 GPUs
#
# Numbers: seeds/000_16ebdbab22d36d08.txt ("Run Embodied-R1.5-VLA on LIBERO"), section "Understand
# the training config" (StarVLA examples/LIBERO/train_files/starvla_cotrain_libero.yaml excerpt)
# unless a comment names StarVLA's file itself. Weights: backbone/embodied_r15.yaml. Data:
# data/libero_all.yaml (+ data.vlm for co-training). Missing ones: the error says what to fetch.
defaults:
  - /backbone: embodied_r15
  - /head: oft
  - /embodiment: libero_franka
  - /data: libero_all
  - /sim: libero
  - /trainer: h100x8
  - _self_

# action_model.action_horizon: 8 (= future_action_window_size 7 + the current step). action_dim 7
# is libero_franka's action (6-DoF delta pose + gripper; "[x, y, z, roll, pitch, yaw, gripper]").
# StarVLA's state_dim 7 is its modality.json's choice; here the state is libero_franka's 8 raw dims.
horizon: 8

head:
  preset: base  # OFT's hidden sizes are not in the source: plug_vla's base preset

data:
  batch_size: 16  # vla_data.per_device_batch_size: 16 (Lightning's batch is per process = per GPU)
  num_workers: 4
  val_fraction: 0.0
  # VLM co-training (datasets.vlm_data: per_device_batch_size 4; trainer.loss_scale vla 1.0, vlm 0.1).
  # Off until a file is given: data.vlm.path=<LLaVA JSON of LLaVA-OneVision-COCO> data.vlm.image_root=<its images>.
  vlm:
    path: null
    batch_size: 4
    loss_scale: 0.1
    image_size: [224, 224]
    fetch: >-
      hf download StarVLA/LLaVA-OneVision-COCO --repo-type dataset --local-dir
      playground/Datasets/LLaVA-OneVision-COCO && unzip playground/Datasets/LLaVA-OneVision-COCO/sharegpt4v_coco.zip
      -d playground/Datasets/LLaVA-OneVision-COCO (StarVLA's data_preparation.sh), then point data.vlm.path
      at one of its LLaVA-format JSON files ({path} was not found)

optim:
  lr: 2.5e-5          # learning_rate.base
  backbone_lr: 1.0e-5  # learning_rate.qwen_vl_interface
  head_lr: 1.0e-4      # learning_rate.action_model
  # Not in seeds/000; StarVLA's starvla_cotrain_libero.yaml: AdamW betas [0.9, 0.95], eps 1e-8,
  # weight_decay 1e-8, cosine_with_min_lr down to 1e-6 (= 0.04 x base), 5000 warmup steps.
  betas: [0.9, 0.95]
  eps: 1.0e-8
  weight_decay: 1.0e-8
  schedule: cosine
  min_lr_ratio: 0.04
  warmup_steps: 5000

trainer:
  # seeds/000: "libero_all training on 8x A100/H800 is around 30K steps, roughly 10 epochs" (the
  # excerpt's max_train_steps is 100000; StarVLA's LIBERO table reports its Qwen3-VL runs at 30K
  # steps, 9.54 epochs). 30K x 16 x 8 GPUs = 3.84M samples.
  max_steps: 30000
  checkpoint_every_n_steps: 10000  # trainer.save_interval: 10000
  keep_checkpoints: -1
  precision: bf16-mixed  # StarVLA: enable_mixed_precision_training, bf16
  gradient_clip_val: 1.0  # StarVLA: max_grad_norm 1.0
  log_every_n_steps: 10
  strategy:
    auto_wrap:  # FSDP units: Qwen3-VL's decoder layers and vision blocks
      - transformers.models.qwen3_vl.modeling_qwen3_vl.Qwen3VLTextDecoderLayer
      - transformers.models.qwen3_vl.modeling_qwen3_vl.Qwen3VLVisionBlock

eval:
  # StarVLA's eval_interval: 100 is an offline action-error check; closed-loop LIBERO rollouts are
  # the separate protocol (50 episodes x 10 tasks per suite): `plug-vla eval <policy> sim=libero`.
  every_n_steps: 0
  episodes: 50

run:
  seed: 42  # StarVLA's seed
