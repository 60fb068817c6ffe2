# @package _global_
# TSGM (the paper's method): image and object graphs, cross graph mixer (model/mixer picks the
# update type; cross by default), memory attention, recurrent policy.
model:
  memory:
    type: graph
    objects: true
