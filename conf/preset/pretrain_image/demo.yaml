# @package _global_
# the demo pipeline's image encoder (make demo): a narrow ResNet18 on 8 training houses,
# about 2 minutes on 2 cores (the cpu preset is the 25-minute one)
num_threads: 2
batch_size: 32
model:
  width: 16
  use_depth: true
data:
  train_houses: 8
  episodes_per_house: 2
  frame_stride: 2
  eval_houses: 6
  eval_places_per_house: 6
  eval_views_per_place: 4
pcl:
  num_clusters: [20, 40]
  warmup_epochs: 1
  temporal_window: 1
trainer:
  accelerator: cpu
  max_epochs: 6
  max_time: "00:00:02:00"
  enable_progress_bar: false
