# @package _global_
# tiny (tests): every stage at its smoke preset, descriptors instead of pretraining, TSGM only,
# one episode per difficulty in one env
stage_preset: smoke
encoders: descriptors
agents: [tsgm]
finetune: [tsgm]
eval_per_difficulty: 1
eval_num_envs: 1
extra:
  evaluate: [max_steps=60]
