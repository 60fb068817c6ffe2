# @package _global_
# the 2-core CPU preset (about 30 min): d = 64 with the default (small) panorama encoder, on the
# preset=cpu collection (data/trajectories/small: 936 episodes, ~35k steps; make it with
# `tsgm-collect preset=cpu`). The encoder is left to the model/encoder group.
num_threads: 1
data_dir: data/trajectories/small
data:
  seq_len: 32
  batch_size: 8
  num_workers: 0            # with cached features one process is faster than a loader
                            # worker (benchmarks/bc_throughput.py: 170 vs 165 samples/s)
  cache_features: true      # frozen features computed once, read every epoch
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
  warmup_steps: 50
checkpoint:
  every_n_steps: 200
trainer:
  accelerator: cpu
  max_steps: 2000            # ~0.65 s a step on the 2-core box (benchmarks/bc_throughput.py)
  max_time: "00:00:30:00"    # a safety cap
  val_check_interval: 500
