# tsgm-pretrain-image: the unsupervised image-similarity encoder of the image graph (a PCL
# relative: in-batch instance contrast + k-means prototypes, docs/pretraining.md), trained on
# panoramas of oracle trajectories in the training houses; similarity figures (near < 1 m vs
# far > 3 m, tau_i, precision@1) measured on held-out test houses.
# Defaults = the 2-core CPU scale (~30 min); preset=smoke (tiny), preset=gpu (paper scale).
defaults:
  - pretrain_image_schema
  - trainer: cpu
  - logger: csv
  - _self_
  - preset: none
  - preset/pretrain_image@_global_: ${preset}
  - debug: none

seed: 0
num_threads: null           # torch intra-op threads; null = torch's default
batch_size: 32              # panoramas a step (two views each)
checkpoint: image_encoder.pt
backbone_checkpoint: null   # tsgm-pretrain-object model.arch=shared's object_encoder.pt: train the image branch on its frozen trunk (one backbone pass for both features); null: a separate ResNet18
model:
  embed_dim: 512
  width: 16                 # ResNet18 width; with backbone_checkpoint it must equal the backbone's (16: the CPU trade-off)
  norm: group               # group | batch
  hidden_dim: 512
  use_depth: true           # RGB-D input; false = RGB only
  max_depth: 10.0           # m -> 1.0 in the depth channel
  image_stage: true         # shared backbone only: one more ResNet stage (layer4's role) before pooling
data:
  cache_dir: data/cache     # relative to the launch directory; git-ignored
  rebuild: false
  seed: 0
  train_split: train
  train_houses: null        # null: all 72 training houses
  episodes_per_house: 3     # oracle episodes per house (~4.3k panoramas at frame_stride 2)
  frame_stride: 2           # keep every 2nd pose of a path
  min_geodesic: 1.5
  max_steps: 200
  eval_split: test
  eval_houses: null
  eval_places_per_house: 12
  eval_views_per_place: 4
  eval_view_radius: 0.75
aug:
  roll: true
  hflip: true
  crop_scale: 0.8
  brightness: 0.3
  contrast: 0.3
  saturation: 0.3
  depth_scale: 0.05
pcl:
  temperature: 0.2
  proto_weight: 1.0
  num_clusters: [100, 200, 400]
  warmup_epochs: 1          # instance loss only before prototypes exist
  kmeans_iters: 20
  alpha: 10.0
  temporal_window: 1        # second view: a kept frame <= 1 away on the trajectory; 0: same frame
optim:
  lr: 1.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 100
  min_lr_ratio: 0.01
  time_aware: true          # with trainer.max_time: the cosine also follows the time budget
eval:
  near: 1.0
  far: 3.0
  paper_tau: 0.75
  batch_size: 64
  init_baseline: true
trainer:
  max_epochs: 10
  max_time: "00:00:25:00"   # training time cap (data + evaluation add ~3 min): ~30 min in all
  enable_checkpointing: false   # the stage writes its own encoder checkpoint

hydra:
  run:
    dir: outputs/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}
  job:
    name: pretrain_image
