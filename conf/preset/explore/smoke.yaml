# @package _global_
num_episodes: 1
difficulty: easy
