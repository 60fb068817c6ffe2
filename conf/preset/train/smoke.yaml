# @package _global_
# tiny, CPU, well under two minutes from a fresh clone: collects 2 easy episodes of a training
# house (conf/preset/collect/smoke.yaml) into <run dir>/data, trains a narrow TSGM for 12 steps
# of 2 lanes x 8 steps, checkpoints every 4 steps.
num_threads: 1
data_dir: null
data:
  seq_len: 8
  batch_size: 2
  val_fraction: 0.0
model:
  dim: 32
  category_dim: 8
  encoder:
    out_dim: 32
    width: 8
    spatial_channels: 4
  memory:
    fit_frames: 32
  mixer:
    rank: 2
  attention:
    heads: 2
  policy:
    hidden_dim: 32
    action_embed_dim: 8
optim:
  lr: 2.0e-3
  warmup_steps: 2
checkpoint:
  every_n_steps: 4
  save_top_k: -1
trainer:
  max_steps: 12
  val_check_interval: null
  log_every_n_steps: 1
  enable_progress_bar: false
