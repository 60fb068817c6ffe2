# @package _global_
# tiny, CPU, well under a minute: one oracle episode in each of 2 training houses, a narrow
# ResNet18, 3 epochs (prototypes from epoch 1), 2 test houses for the metrics.
num_threads: 2
batch_size: 16
model:
  width: 16
  hidden_dim: 64
  embed_dim: 64
data:
  train_houses: 2
  episodes_per_house: 1
  frame_stride: 2
  eval_houses: 2
  eval_places_per_house: 3
  eval_views_per_place: 3
pcl:
  num_clusters: [3, 6]
  warmup_epochs: 1
optim:
  lr: 2.0e-3
  warmup_steps: 2
eval:
  batch_size: 16
trainer:
  max_epochs: 3
  max_time: null
  log_every_n_steps: 1
  enable_progress_bar: false
