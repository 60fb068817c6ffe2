# @package _global_
# the 2-core scale: 4 envs (one process each) over all training houses and difficulties, in
# two groups stepped in turn (the learner acts for one while the other's processes step),
# 2 learner threads in the update (the envs wait then; beside another job use update_threads=1:
# two threads on a shared core made an update 4x slower, docs/rl.md), 64-step rollouts, up to 20k frames or
# 20 minutes (benchmarks/ppo_fps.py; docs/rl.md). Start it from the CPU BC run:
#   tsgm-finetune preset=cpu bc_checkpoint=outputs/train/<run>/checkpoints/last.ckpt
# (from scratch, the model is the BC CPU preset's: d = 64, small encoder).
num_threads: 1
update_threads: 2
device: cpu
max_minutes: 20
progress: true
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
  num_envs: 4
  env_groups: 2
  num_steps: 64
  total_frames: 20480
  num_minibatches: 2
  update_epochs: 2
checkpoint:
  every_n_updates: 20
