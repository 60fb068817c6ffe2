# @package _global_
# make demo: every stage at its demo preset (conf/preset/<stage>/demo.yaml), TSGM / VGM /
# RGBD+RL, PPO for TSGM, 9 test_mini episodes (3 per difficulty) per agent
stage_preset: demo
