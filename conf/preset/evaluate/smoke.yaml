# @package _global_
episodes: test_mini
max_episodes: 3
progress: false
