# OpenVLA-OFT: parallel decoding of the whole chunk, MLP-ResNet, L1 loss
name: oft
horizon: ${horizon}
