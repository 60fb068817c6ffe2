# @package _global_
# the demo pipeline's PPO (make demo): 2 env processes over the training houses, 64-step
# rollouts, 2 minutes from the BC checkpoint the pipeline passes (bc_checkpoint=...)
num_threads: 1
device: cpu
max_minutes: 2
progress: false
model:
  dim: 64
  category_dim: 16
  mixer:
    rank: 2
  policy:
    hidden_dim: 128
    action_embed_dim: 16
env:
  vector: async
ppo:
  num_envs: 2
  num_steps: 64
  total_frames: 20480
  num_minibatches: 2
  update_epochs: 2
checkpoint:
  every_n_updates: 10
