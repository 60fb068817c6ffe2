# A Lightning Trainer on one GPU, bf16 mixed precision.
defaults:
  - cpu
  - _self_

accelerator: gpu
devices: 1
precision: bf16-mixed
benchmark: true
