# Memory attention: transformer-decoder cross-attention (goal and current observation as
# queries over the image and object memories), post-norm, with a learned null slot.
heads: 4
ff_mult: 2
dropout: 0.0
