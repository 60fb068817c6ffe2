# @package _global_
# the paper's scale on a GPU node: every stage at its gpu preset, PPO for all four agents, the
# full test set (3 x 1,007 episodes) over 16 env processes
stage_preset: gpu
agents: [tsgm, vgm, rgbd_rl, smt]
finetune: [tsgm, vgm, rgbd_rl, smt]
eval_episodes: test
eval_per_difficulty: null
eval_num_envs: 16
eval_device: auto         # the agents act on the GPU (the envs stay CPU processes)
backbone: separate          # the paper's two full ResNet18 encoders (the gpu stage presets)
