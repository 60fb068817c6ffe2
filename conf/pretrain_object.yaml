# tsgm-pretrain-object: the object encoder (ResNet18 conv4 + ROI-align + MLP, Appendix B),
# trained with Supervised Contrastive learning on object instance ids in the training houses;
# NMI, purity and tau_o measured on held-out test-house objects (docs/pretraining.md).
# Defaults = the 2-core CPU scale (~30 min); preset=smoke (tiny), preset=gpu (paper scale).
defaults:
  - pretrain_object_schema
  - trainer: cpu
  - logger: csv
  - _self_
  - preset: none
  - preset/pretrain_object@_global_: ${preset}
  - debug: none

seed: 0
num_threads: null           # torch intra-op threads; null = torch's default
places_per_batch: 8         # a batch = whole places (all their views): ~32 panoramas
temperature: 0.1            # SupCon temperature
checkpoint: object_encoder.pt
model:
  arch: shared              # shared: one trunk for the object and (later) image features; object: ObjectEncoder
  embed_dim: 32             # D of the visual feature F^o (L2-normalised)
  width: 16                 # ResNet18 width (64 = the standard network; 16: the measured CPU trade-off, docs/pretraining.md)
  norm: group               # group | batch (encoders.py explains the choice)
  output_stride: 8          # conv4 at stride 8 (dilated) for 64-px-high panoramas; 16 = stock
  roi_size: 3               # ROI-align output cells per side
  hidden_dim: 512
  num_categories: 91        # COCO ids incl. 0 = background
  category_hidden: 32
  category_dim: 32
  use_depth: true           # shared only: RGB-D input (depth / max_depth as a 4th channel)
  max_depth: 10.0
  input_scale: 1.0          # shared only: resize the panorama by this factor before the trunk
data:
  cache_dir: data/cache     # relative to the launch directory; git-ignored
  rebuild: false            # true: rebuild the cache files even if they exist
  seed: 0
  train_split: train
  train_houses: null        # null: all 72 training houses
  places_per_house: 30
  views_per_place: 4
  view_radius: 2.0          # m, views of a place lie within this radius, in line of sight
  eval_split: test          # the paper picks tau_o on the test scenes; `val` is the clean choice
  eval_houses: null
  eval_places_per_house: 12
  eval_views_per_place: 4
  max_detections: 32
  min_pixels: 12
aug:
  hflip: true
  brightness: 0.1
  contrast: 0.1
  box_jitter: 0.05
optim:
  lr: 1.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 100
  min_lr_ratio: 0.01
  time_aware: true          # with trainer.max_time: the cosine also follows the time budget
eval:
  cluster_method: kmeans    # kmeans | agglomerative (average linkage, cosine); both reported
  paper_tau: 0.8
  batch_size: 64
  init_baseline: true       # also report the untrained encoder's figures
trainer:
  max_steps: 2000
  max_time: "00:00:25:00"   # training time cap (data + evaluation add ~3 min): ~30 min in all
  enable_checkpointing: false   # the stage writes its own encoder checkpoint

hydra:
  run:
    dir: outputs/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}
  job:
    name: pretrain_object
