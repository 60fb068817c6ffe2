# The original's panorama encoder: GroupNorm ResNet18 on RGB-D (from scratch), 1x1 compression,
# flattened 2 x 8 map -> 512.
arch: resnet18
out_dim: 512
width: 64
norm: group
use_depth: true
max_depth: 10.0
spatial_channels: 32
image_height: 64
image_width: 252
