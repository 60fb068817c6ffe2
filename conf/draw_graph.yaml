# tsgm-draw-graph: build the topological semantic graph along an oracle episode and draw it
# (image nodes: blue circles, object nodes: pink triangles, path coloured by time) + a GIF.
defaults:
  - draw_graph_schema
  - _self_
  - preset: none
  - preset/draw_graph@_global_: ${preset}

episodes: test_mini        # a committed set name or a path to an episode file
episode_index: 25          # test_mini 20-29 are hard episodes
encoder: descriptor        # descriptor (training-free) | checkpoint
image_checkpoint: null     # with encoder=checkpoint: tsgm-pretrain-image's encoder.pt
object_checkpoint: null    # with encoder=checkpoint: tsgm-pretrain-object's encoder.pt
fit_poses: 120             # descriptor: training-house poses its mean spectrum is fitted on
gif: true
gif_every: 2
seed: 0
memory:                    # + the graph rules (tsgm.memory.graph.GraphConfig's defaults)
  objects: true            # false: the image-only graph (VGM's; localisation by tau_i alone)

hydra:
  run:
    dir: outputs/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}
  job:
    name: draw_graph
