# @package _global_
# tiny (tests): every stage at its smoke preset, descriptors instead of pretraining, TSGM only,
# one episode per difficulty in one env; one DAgger round (episodes capped at 60 steps)
stage_preset: smoke
il_rounds: 1
il_max_steps: 60
encoders: descriptors
agents: [tsgm]
finetune: [tsgm]
eval_per_difficulty: 1
eval_num_envs: 1
extra:
  evaluate: [max_steps=60]
