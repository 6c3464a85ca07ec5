# @package _global_
# Demo: timm + OFT on the MuJoCo pick task, trained on a 2-core CPU in minutes (plug-vla demo)
defaults:
  - /backbone: timm
  - /head: oft
  - /embodiment: demo_arm
  - /sim: mujoco
  - /trainer: cpu
  - _self_

horizon: 8

backbone:
  # FiLM on the stem's colour features too: without it most runs never learnt to read the
  # instruction by step 1500 (docs/EVAL.md, "Run-to-run spread")
  film_stem: true

data:
  datasets:
    - root: outputs/demo/dataset
      repo_id: local/demo_pick
  batch_size: 64
  num_workers: 0
  cache_decoded: true
  val_fraction: 0.0

optim:
  lr: 1.0e-3
  weight_decay: 1.0e-4
  schedule: cosine
  warmup_steps: 50

eval:
  every_n_steps: 0
  episodes: 10
  replan_every: 4

run:
  dir: null          # default: runs/<recipe>/<time>
  seed: 0
  resume: null       # a checkpoint path, or "auto"
  threads: 2
