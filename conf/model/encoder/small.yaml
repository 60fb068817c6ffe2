# The small CPU panorama encoder: 4 GroupNorm convolutions (width 16/32/32/64, circular width
# padding), 1x1 compression, flattened 4 x 16 map -> 128.
arch: small
out_dim: 128
width: 16
norm: group
use_depth: true
max_depth: 10.0
spatial_channels: 16
image_height: 64
image_width: 252
