# @package _global_
# make demo: every stage at its demo preset (conf/preset/<stage>/demo.yaml), TSGM / VGM /
# RGBD+RL, PPO for TSGM, 9 test_mini episodes (3 per difficulty) per agent. Agents trained for
# minutes do not navigate yet, so the released TSGM agents (imitation, and PPO from imitation)
# play the same episodes beside them: what the platform's full recipe gives
stage_preset: demo
released: [tsgm, tsgm_ppo]
