# @package _global_
# Embodied-R1.5-VLA on LIBERO (libero_all) with a pi0-style flow expert on the Qwen3-VL layer K/V (StarVLA's QwenPI)
#
# Everything but the head is libero/er15_oft (seeds/000: "try QwenPI or QwenGR00T"). Expert sizes
# and flow steps are not in the source: pi0's expert (width 1024, 18 layers, joint attention) and
# openpi's 10 Euler steps.
defaults:
  - /libero/er15_oft
  - override /head: flow
  - _self_

head:
  preset: pi0
  num_steps: 10
