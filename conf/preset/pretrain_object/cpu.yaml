# @package _global_
# the 2-core CPU preset: about 30 minutes in all (data ~2 min, 2000 steps, evaluation ~1 min).
# Equal to the root defaults, spelled out so the run measured in docs/pretraining.md stays
# reproducible if the defaults move.
num_threads: 2
places_per_batch: 8
model:
  arch: shared              # one backbone for both graph encoders (the image stage adds its branch)
  width: 16                 # the measured trade-off (docs/pretraining.md, "Choosing the backbone")
  use_depth: true
  output_stride: 8
data:
  train_houses: null
  places_per_house: 30
  views_per_place: 4
  eval_houses: null
  eval_places_per_house: 12
  eval_views_per_place: 4
trainer:
  accelerator: cpu
  max_steps: 2000
  max_time: "00:00:25:00"
