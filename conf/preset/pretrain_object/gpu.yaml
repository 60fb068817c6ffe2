# @package _global_
# paper scale on one GPU: 72 training houses x 100 places x 4 views (~29k panoramas, ~145k
# detections), 128 panoramas a batch, 20k steps; evaluation on all 14 test houses, 25 places each.
num_threads: null
places_per_batch: 32
model:                      # the separate full-width ResNet18 encoders (docs/pretraining.md)
  arch: object
  width: 64
  use_depth: false
data:
  places_per_house: 100
  views_per_place: 4
  eval_places_per_house: 25
  eval_views_per_place: 4
optim:
  lr: 1.0e-3
  warmup_steps: 1000
eval:
  batch_size: 256
trainer:                    # as conf/trainer/gpu.yaml (a preset cannot swap groups); for all
  accelerator: gpu          # GPUs of a node add trainer=ddp
  precision: bf16-mixed
  benchmark: true
  max_steps: 20000
  max_time: null
