# @package _global_
# Embodied-R1.5-VLA on LIBERO (libero_all) with FAST action tokens decoded by the Qwen3-VL LM (StarVLA's QwenFAST)
#
# Everything but the head is libero/er15_oft (seeds/000: "try QwenPI or QwenGR00T", FAST tokenized
# actions as the alternative to OFT). Head sizes are not in the source: pi0-FAST's tokenizer settings.
defaults:
  - /libero/er15_oft
  - override /head: fast
  - _self_

head:
  preset: pi0_fast  # DCT scale 10, BPE vocabulary 1024 (openpi's FAST), tokens in the LM's vocab tail
