# @package _global_
episodes: test_mini
max_episodes: 3
progress: false
graph:
  fit_poses: 20            # localization=true: a quick descriptor fit
