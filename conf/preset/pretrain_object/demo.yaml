# @package _global_
# the demo pipeline's object encoder (make demo): a narrow ResNet18 on 8 training houses,
# about 2 minutes on 2 cores (the cpu preset is the 25-minute one)
num_threads: 2
places_per_batch: 8
model:
  arch: shared
  width: 16
  hidden_dim: 256
data:
  train_houses: 8
  places_per_house: 12
  views_per_place: 4
  eval_houses: 6
  eval_places_per_house: 6
  eval_views_per_place: 4
trainer:
  accelerator: cpu
  max_steps: 300
  max_time: "00:00:02:00"
  enable_progress_bar: false
