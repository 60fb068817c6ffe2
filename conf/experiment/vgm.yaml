# @package _global_
# VGM baseline (Kwon et al. 2021): the image graph only - no detections reach the graph builder,
# no object memory; localisation on image similarity alone. The mixer runs the image graph's
# self updates (a goal-conditioned graph network, as VGM's).
defaults:
  - override /model/mixer: none
model:
  memory:
    type: graph
    objects: false
