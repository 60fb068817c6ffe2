# @package _global_
episodes: test_mini
episode_index: 0
gif: false
fit_poses: 20
