# tsgm-train: behaviour cloning of the TSGM agent (or a baseline) on tsgm-collect trajectories
# (paper Section 3.6: L_bc = L_act + lambda L_aux), the graph memory built step by step with the
# frozen encoders inside each training step (docs/training.md, docs/model.md).
# Defaults = TSGM with the small CPU encoder on the paper's data (data/trajectories/paper);
# preset=smoke (tiny, collects its own 2 episodes), debug=fdr (fast_dev_run on the smoke data),
# preset=cpu (2-core scale on data/trajectories/small), preset=gpu (paper scale, ResNet18).
# Baselines: experiment=vgm | rgbd_rl. Table 3 ablation:
#   tsgm-train -m model/mixer=none,visual,object,cross seed=0,1,2
defaults:
  - train_schema
  - model/encoder: small
  - model/mixer: cross
  - model/attention: decoder
  - model/policy: gru
  - trainer: cpu
  - logger: csv
  - _self_
  - experiment: tsgm
  - preset: none
  - preset/train@_global_: ${preset}
  - debug: none

seed: 0
num_threads: null           # torch intra-op threads; null = torch's default (1 on a busy box)
data_dir: data/trajectories/paper   # a tsgm-collect output; null: collect the tiny smoke data
extra_data_dirs: []         # more collections trained on with it (DART data, DAgger rounds)
ckpt_path: null             # resume: a checkpoint, or a directory (its newest .ckpt)
debug_nan_at_step: null     # test hook: NaN loss at this global step
final_fraction: 0.1         # metrics.json train figures over the last 10 % of steps
data:
  seq_len: 32               # T, steps per window (truncated BPTT)
  batch_size: 8             # B lanes
  num_workers: 0             # DataLoader worker processes
  encode_in_workers: false  # run the frozen graph encoders in the workers' collate (CPU)
  cache_features: false     # compute the frozen features once into <data_dir>/features/<hash>/
                            # and read them (then encode_in_workers is not needed)
  cache_threads: null       # torch threads of that one-off pass; null = every core (set your
                            # share when other runs use the machine: they thrash otherwise)
  val_fraction: 0.05        # houses held out whole (stable hash) for validation
  train_fraction: 1.0       # of the other houses, the fraction trained on, whole (nested: 0.25's
                            # within 0.5's): a data-size point without a second collection
  verify: size              # shard check on opening: none | size | sha256
  successful_only: true
  augment:                  # training windows only; needs cache_features=false (live features)
    mirror: 0.0             # probability an episode is mirrored left-right (turns swapped)
    goal_roll: false        # a random horizontal roll of the goal panorama (goal heading)
model:
  _target_: tsgm.models.agent.TSGMAgent
  dim: 128                  # d: node states, queries, embeddings
  category_dim: 32          # object category embedding (two-layer network, Appendix B)
  fusion: late              # late: observation and goal encoded apart (the paper) | early: the goal's channels stacked onto each observation's (FGPrompt)
  goal_objects: false       # the goal image's detected objects query the object memory too (the reference's; TSGM only)
  node_age: false           # an embedding of each image node's age (the current node its own): a "where am I" cue
  goal_similarity: false    # the cosine of the observation's and the goal's frozen image features, fed to the policy and aux heads: a "this looks like the goal" cue (graph variants)
  memory:
    type: graph             # graph | none (rgbd_rl)
    objects: true           # object nodes (TSGM); false: image graph only (VGM)
    image_checkpoint: null  # frozen image encoder (tsgm-pretrain-image); null: PanoramaDescriptor
    object_checkpoint: null # frozen object encoder (tsgm-pretrain-object); null: box statistics
    fit_frames: 256         # training-shard panoramas the descriptor is fitted on
    # + the graph rules, defaults from tsgm.memory.graph.GraphConfig (docs/memory.md): e.g.
    # max_image_nodes (N = 100), image_threshold (tau_i = 0.75, Appendix A), object_threshold
    # (tau_o = 0.8), co_threshold (CO > 10 %, Appendix B)
    backend: auto           # graph step: auto (C on CPU where it applies) | torch | native
loss:
  aux_weight: 1.0           # lambda
  inflection_weight: 1.0    # action-loss weight where the label changes (Wijmans et al. 2019: ~1/p(inflection), ~2.5 here); 1 = off
  stop_weight: 1.0          # action-loss weight on STOP labels; 1 = off
  prev_action_dropout: 0.0  # probability a training step's previous-action input is hidden; 0 = off
  direction_weight: 0.0     # goal-relative heads (model.policy.direction_bins > 0): CE of the goal / path direction + smooth L1 of log distance; 0 = off
  attention_weight: 0.0     # graph agents: NLL of the observation query's attention on the image node created closest to the agent (the stored poses label it); 0 = off
  goal_attention_weight: 0.0  # graph agents: NLL of the goal query's attention on the node closest to the goal, or its null slot if none is within goal_attention_radius; 0 = off
  goal_attention_radius: 2.0  # metres
optim:
  lr: 5.0e-4
  weight_decay: 1.0e-4
  warmup_steps: 100
  min_lr_ratio: 0.1
  fit_to_time: true         # with trainer.max_time: the cosine schedule's length from the measured step rate (ends inside the cap)
selection:                  # best.ckpt by navigation instead of validation loss (episodes: null = off)
  episodes: null            # an episode set played every every_n_steps and after the last step, e.g. val_mini
  every_n_steps: 500
  max_episodes: null        # the first n episodes of the set
  num_envs: 2
  vector: sync              # sync (in the training process) | async (one process per env)
  seed: 0
  deterministic: false      # sampled actions, as tsgm-evaluate's default for learned agents
  stop_threshold: null      # the stop rule (tsgm-evaluate stop_threshold)
  max_steps: 200            # actions per episode (the evaluation's 500 is slower and rarely used)
  stop_thresholds: []       # after training: the best agent played with each stop rule (null: sampled STOP); the best is stored in best.ckpt
checkpoint:
  every_n_steps: 500
  save_top_k: 1             # periodic checkpoints kept (-1: all); last.ckpt at the end
  dirname: checkpoints
trainer:
  max_steps: 20000
  max_time: null
  gradient_clip_val: 1.0
  val_check_interval: 1000  # training steps between validations
  check_val_every_n_epoch: null
  log_every_n_steps: 10

hydra:
  run:
    dir: outputs/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}
  job:
    name: train
    config:
      override_dirname:     # a multirun's logger group: its overrides without these keys
        exclude_keys: [seed, data_dir, ckpt_path, num_threads, preset, debug, logger, trainer]
