# SmolVLM2-500M-Video-Instruct (G0Tiny's backbone) from a local Hugging Face folder
name: smolvlm
# seeds/001: "HuggingFaceTB/SmolVLM2-500M-Video-Instruct is used for pretrained model and tokenizer
# paths ... make sure the SmolVLM2 pretrained model and tokenizer path can be resolved, especially
# on offline training machines". PLUG_VLA_MODELS relocates the folder.
pretrained: ${oc.env:PLUG_VLA_MODELS,playground/Pretrained_models}/SmolVLM2-500M-Video-Instruct
fetch: huggingface-cli download HuggingFaceTB/SmolVLM2-500M-Video-Instruct --local-dir {path}
image_size: 512  # seeds/001 table: "SigLIP-style vision transformer, 512 image size, 16 patch size"
# The expert reads the VLM's per-layer K/V ("joint VLM cache" in seeds/001's diagram); the prefix
# layout is lerobot SmolVLA's (G0Tiny's own layout is not in the source).
prefix: smolvla
