# @package _global_
# make reproduce: every stage at its 2-core cpu preset (~25-30 min each), all four agents
# (tsgm, vgm, rgbd_rl, smt), PPO for TSGM, the whole test_mini set (30 episodes)
stage_preset: cpu
agents: [tsgm, vgm, rgbd_rl, smt]
eval_per_difficulty: null
