# Embodied-R1.5 (8B, Qwen3-VL-8B-Instruct architecture) from a local Hugging Face folder
name: qwen3_vl
# seeds/000 "Download Embodied-R1.5-VLA-LIBERO": `huggingface-cli download IffYuan/Embodied-R1.5
# --local-dir playground/Pretrained_models/Embodied-R1.5`; StarVLA's qwenvl.base_vlm points there.
# PLUG_VLA_MODELS relocates the playground/Pretrained_models folder.
pretrained: ${oc.env:PLUG_VLA_MODELS,playground/Pretrained_models}/Embodied-R1.5
fetch: huggingface-cli download IffYuan/Embodied-R1.5 --local-dir {path}
# StarVLA sets flash_attention_2; flash-attn is no plug_vla dependency, and PyTorch's SDPA runs
# flash kernels on H100 by itself.
attn_implementation: sdpa
# StarVLA's starvla_cotrain_libero.yaml (trainer.enable_gradient_checkpointing: true); seeds/000:
# "reduce batch or enable gradient checkpointing" when memory grows.
gradient_checkpointing: true
# StarVLA resizes LIBERO frames to 224 (vla_data.default_image_resolution [3, 224, 224]; not in
# seeds/000): 7 x 7 merged 32-px cells = 49 tokens per camera.
image_size: 224
