# @package _global_
# RGBD + RL baseline (TargetDriven): no explicit memory, the recurrent policy on the current and
# goal panorama embeddings only (implicit memory).
model:
  memory:
    type: none
    objects: false
