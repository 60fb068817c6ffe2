# @package _global_
# fast_dev_run (Lightning): one training batch (and one validation batch when there is a
# validation set), no checkpoints, no logger; checks that a config runs. On top of the scale
# preset: tsgm-train preset=smoke debug=fdr
trainer:
  fast_dev_run: true
