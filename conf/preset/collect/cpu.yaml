# @package _global_
# the 2-core CPU set (preset=cpu): all 72 training houses x 13 episodes = 936 episodes (312 per
# difficulty), ~35k steps. Sized so that collection plus the one-off feature caching of BC fits
# about 15 minutes on 2 cores, from rates measured on this machine (docs/data.md): collection
# 154 steps/s with 2 workers (3.8 min), caching with the ResNet18 encoders ~52 steps/s
# (11 min; the shared width-16 backbone of the cpu pretraining presets: 438 frames/s, 1.3 min).
# Validation holds out whole houses (tsgm-train data.val_fraction: 4 of the 72).
name: small
num_houses: null
episodes_per_house: 13
episodes_per_shard: 13
workers: 2
