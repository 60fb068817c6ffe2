# @package _global_
# SMT baseline (Scene Memory Transformer, Fang et al. 2019): every past observation is a memory
# entry and the policy reads the memory by transformer attention, with no graph structure. Over
# the shared parts: the image memory with tau_i above any cosine similarity (no observation is
# ever "the same place", so every step adds an entry; the chain edges it makes are never read),
# no objects, no message passing (L = 0), the same goal/observation-query memory attention.
# SMT's self-attention encoder over the memory and its pose embedding are left out (the agent
# has no pose).
defaults:
  - override /model/mixer: none
model:
  memory:
    type: graph
    objects: false
    image_threshold: 1.01
    max_image_nodes: 500      # the episode length: the whole history
  mixer:
    L: 0
