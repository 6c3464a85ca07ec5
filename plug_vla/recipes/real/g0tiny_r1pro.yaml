# @package _global_
# G0Tiny on a Galaxea R1 Pro (eef_torso): SmolVLM2-500M + 720x16 flow expert, 3 cameras, 32-step chunks
#
# Numbers: seeds/001_bae3a4a6edd673cb.txt ("Fine-tune G0Tiny with LeRobot"), table "G0Tiny
# Architecture From Public Configs" (GalaxeaVLA configs/model/vla/g0tiny.yaml) and "Running
# Fine-tuning". Weights: backbone/smolvlm2_500m.yaml. Data: your own R1 Pro LeRobot dataset(s).
# The network is G0Tiny's exactly (GalaxeaVLA 55d09c8: the smolvlm backbone's prefix g0tiny and the flow
# head's pattern g0tiny), so G0Tiny's released checkpoint (G0Tiny_260120) imports into it:
#   plug-vla import galaxea playground/Pretrained_models/G0Tiny_260120 runs/g0tiny_imported \
#       --tokenizer playground/Pretrained_models/SmolVLM2-500M-Video-Instruct
# (docs/SEEDS.md, "GalaxeaVLA G0Tiny"). As written, this recipe starts from the SmolVLM2 weights with a
# fresh expert; `init.policy=runs/g0tiny_imported` starts it from the imported G0Tiny instead (its
# weights, and its statistics unless init.norm_stats=data: G0Tiny's use_pretrained_norm_stats).
defaults:
  - /backbone: smolvlm2_500m
  - /head: flow
  - /embodiment: r1pro_eef_torso_g0tiny
  - /trainer: h100
  - _self_

horizon: 32  # "Action horizon: action_size: 32, so the policy predicts a 32-step chunk"

backbone:
  # G0Tiny's VLM: SmolVLM2's first 16 text layers (g0tiny.yaml joint.num_hidden_layers: 16), its
  # prompt and soft-capped bidirectional attention, no LM head (tied to the embeddings: no parameters)
  prefix: g0tiny
  layers: 16
  config:
    tie_word_embeddings: true
    text_config:
      tie_word_embeddings: true

head:
  preset: g0tiny  # "Action expert: 720 hidden size, 16 layers, flow-matching action generation";
  # the preset is G0Tiny's expert (pattern g0tiny: joint soft-capped attention with all 16 VLM layers)
  width: 720
  depth: 16
  num_steps: 10  # "Inference: num_inference_steps: 10 for flow sampling"

embodiment:
  # "the R1 Pro config uses 1 observation step and 3 cameras" (head_rgb, left_wrist_rgb,
  # right_wrist_rgb, resized to the 512 px input by the backbone); one observation step is
  # plug_vla's only mode. Poses relative + 6D (rows), q01/q99 stats, action grippers fixed 0/100:
  # r1pro_eef_torso with convention g0tiny (embodiment/r1pro_eef_torso_g0tiny.yaml).
  horizon: 32

data:
  # seeds/001's task config: `data.dataset.dataset_dirs: [/data/lerobot/my_pick_place_001, ...]`;
  # PLUG_VLA_DATA relocates playground/Datasets. List several datasets to mix them (weights).
  datasets:
    - repo_id: local/r1pro_my_task
      root: ${oc.env:PLUG_VLA_DATA,playground/Datasets}/r1pro_eef_torso/my_task
      fetch: >-
        record it on the robot: 50-100 successful episodes in Galaxea's LeRobot layout
        (observation.images.{head_rgb,left_wrist_rgb,right_wrist_rgb}, observation.state.<part>,
        action.<part>; seeds/001 "What the LeRobot Dataset Should Look Like"), converted to LeRobot
        v3.0 (docs/data.md), at {path}, or point data.datasets at yours
  batch_size: 16  # "Training defaults: batch size 16"
  num_workers: 4
  val_fraction: 0.1  # "keep a separate validation split"

optim:
  lr: 6.0e-5  # "learning rate 6e-5"
  schedule: cosine  # "cosine schedule"
  warmup_steps: 200  # "warmup_steps 200-500" (the first-run table's low end)
  min_lr_ratio: 0.0

trainer:
  max_steps: -1  # train by epochs
  max_epochs: 4  # "4 epochs"
  precision: bf16-mixed  # "bf16 enabled"
  # OOM: "reduce micro-batch and accumulate gradients": data.batch_size=4 trainer.accumulate_grad_batches=4
  # keeps the effective batch at 16 (seeds/001 "Running Fine-tuning").
  accumulate_grad_batches: 1
  check_val_every_n_epoch: 1
  checkpoint_every_n_steps: 0
