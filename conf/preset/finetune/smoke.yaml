# @package _global_
# tiny, CPU, from scratch, well under a minute: a narrow TSGM, two in-process envs in the
# smallest training house (1004, 21 m2) on easy episodes, two updates of 2 envs x 8 steps.
num_threads: 1
device: cpu
fit_frames: 16
progress: false
model:
  dim: 32
  category_dim: 8
  encoder:
    out_dim: 32
    width: 8
    spatial_channels: 4
  mixer:
    rank: 2
  attention:
    heads: 2
  policy:
    hidden_dim: 32
    action_embed_dim: 8
env:
  house_seeds: [1004]
  difficulty: [easy]
  max_steps: 40
  vector: sync
ppo:
  num_envs: 2
  num_steps: 8
  total_frames: 32
  num_minibatches: 2
  update_epochs: 2
checkpoint:
  every_n_updates: 1
  keep: 1
