# @package _global_
# paper scale on one GPU node: 16 env processes (one per CPU core), the learner on the GPU,
# 10M frames (Appendix A). From scratch, the model is the BC GPU preset's (ResNet18, d = 512).
num_threads: 4             # the learner's CPU threads (its update runs on the GPU) beside
                           # 16 env processes of one thread each: 20 on 16 cores, not 16 x 16
device: cuda
model:
  dim: 512
  encoder:
    arch: resnet18
    out_dim: 512
    width: 64
    spatial_channels: 32
  policy:
    hidden_dim: 512
env:
  vector: async
ppo:
  num_envs: 16
  num_steps: 128
  total_frames: 10000000
  num_minibatches: 4
checkpoint:
  every_n_updates: 50
