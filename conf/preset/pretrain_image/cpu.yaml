# @package _global_
# the 2-core CPU preset: about 30 minutes in all. Equal to the root defaults, spelled out so
# the run measured in docs/pretraining.md stays reproducible if the defaults move.
num_threads: 2
batch_size: 32
model:
  width: 16                 # = the object stage's shared trunk (backbone_checkpoint)
  use_depth: true
data:
  train_houses: null
  episodes_per_house: 3
  frame_stride: 2
  eval_houses: null
  eval_places_per_house: 12
  eval_views_per_place: 4
pcl:
  num_clusters: [100, 200, 400]
  warmup_epochs: 1
  temporal_window: 1
trainer:
  accelerator: cpu
  max_epochs: 10
  max_time: "00:00:25:00"
