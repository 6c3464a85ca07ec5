# timm vision tower + a small transformers text encoder (tokenizer fit on the dataset's tasks)
name: timm
preset: demo
