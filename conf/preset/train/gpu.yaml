# @package _global_
# paper scale on one GPU: ResNet18 panorama encoder, d = 512, the paper's collection
# (data/trajectories/paper, 14,400 episodes), 16 lanes x 32 steps, bf16. For all GPUs of a node
# add trainer=ddp (the lane sampler shards episodes by rank). A preset cannot swap config
# groups, so the encoder values are spelled out (= conf/model/encoder/resnet18.yaml).
num_threads: null
data_dir: data/trajectories/paper
data:
  seq_len: 32
  batch_size: 16
  num_workers: 4
  val_fraction: 0.05
  cache_features: true      # the frozen features computed once on the GPU, read every epoch
model:
  dim: 512
  encoder:
    arch: resnet18
    out_dim: 512
    width: 64
    spatial_channels: 32
  policy:
    hidden_dim: 512
optim:
  lr: 2.5e-4
  warmup_steps: 500
checkpoint:
  every_n_steps: 1000
trainer:                    # as conf/trainer/gpu.yaml
  accelerator: gpu
  precision: bf16-mixed
  benchmark: true
  max_steps: 50000
  val_check_interval: 2000
