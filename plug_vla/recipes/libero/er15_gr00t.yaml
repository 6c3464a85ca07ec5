# @package _global_
# Embodied-R1.5-VLA on LIBERO (libero_all) with the GR00T DiT flow head (StarVLA's QwenGR00T)
#
# Everything but the head is libero/er15_oft (seeds/000: "try QwenPI or QwenGR00T"). The head's
# numbers are not in seeds/000; they are StarVLA's starvla_cotrain_libero.yaml action_model for
# QwenGR00T: DiT-B (12 heads x 64), 16 layers, hidden 1024, 4 inference steps, Beta(1.5, 1.0)
# time with noise_s 0.999.
defaults:
  - /libero/er15_oft
  - override /head: gr00t
  - _self_

head:
  preset: null  # er15_oft's OFT preset does not apply
  heads: 12
  head_dim: 64
  depth: 16
  hidden: 1024
  num_steps: 4
  time_alpha: 1.5
  time_beta: 1.0
  noise_s: 0.999
  num_embodiments: 32
