# @package _global_
# paper scale on one GPU: 30 oracle episodes in each of the 72 training houses, every pose
# (~85k panoramas), 256 a batch, 50 epochs (10 of instance loss only, as PCL's warm-up);
# evaluation on all 14 test houses, 25 places each.
num_threads: null
batch_size: 256
model:                      # the separate full-width ResNet18 (the pipeline's gpu preset:
  width: 64                 # backbone=separate)
data:
  episodes_per_house: 30
  frame_stride: 1
  eval_places_per_house: 25
pcl:
  num_clusters: [1000, 2500, 5000]
  warmup_epochs: 10
  temporal_window: 2
optim:
  lr: 1.0e-3
  warmup_steps: 1000
eval:
  batch_size: 256
trainer:                    # as conf/trainer/gpu.yaml (a preset cannot swap groups); for all
  accelerator: gpu          # GPUs of a node add trainer=ddp
  precision: bf16-mixed
  benchmark: true
  max_epochs: 50
  max_time: null
