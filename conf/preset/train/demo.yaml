# @package _global_
# the demo pipeline's BC (make demo): the cpu preset's model on the demo collection
# (data/trajectories/demo, or the pipeline's data_dir) for 2.5 minutes
num_threads: 1
data_dir: data/trajectories/demo
data:
  seq_len: 32
  batch_size: 8
  num_workers: 1
  encode_in_workers: true
  val_fraction: 0.05
model:
  dim: 64
  category_dim: 16
  mixer:
    rank: 2
  policy:
    hidden_dim: 128
    action_embed_dim: 16
optim:
  lr: 1.0e-3
  warmup_steps: 30
checkpoint:
  every_n_steps: 100
trainer:
  accelerator: cpu
  max_steps: 400
  max_time: "00:00:02:30"
  val_check_interval: 100
  enable_progress_bar: false
