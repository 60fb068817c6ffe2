# @package _global_
# tiny, CPU, well under a minute: 2 training houses x 3 places x 3 views, a narrow ResNet18,
# 15 steps on the same small set (so the loss must fall), 2 test houses for the metrics.
num_threads: 2
places_per_batch: 6
model:
  width: 16
  hidden_dim: 64
data:
  train_houses: 2
  places_per_house: 3
  views_per_place: 3
  eval_houses: 2
  eval_places_per_house: 2
  eval_views_per_place: 3
optim:
  lr: 2.0e-3
  warmup_steps: 2
eval:
  batch_size: 16
trainer:
  max_steps: 15
  max_time: null
  log_every_n_steps: 1
  enable_progress_bar: false
