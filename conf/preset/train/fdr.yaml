# @package _global_
# fast_dev_run (Lightning): the smoke setting, one training batch (and one validation batch
# when there is a validation set), no checkpoints, no logger. Checks that a config runs.
defaults:
  - smoke
trainer:
  fast_dev_run: true
