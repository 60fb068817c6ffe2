# @package _global_
# overfit (Lightning's overfit_batches): train on the first 2 batches of every epoch, with
# validation on the same batches; the loss should fall towards zero. Combine with a scale:
# tsgm-train preset=smoke debug=overfit
trainer:
  overfit_batches: 2
