# tsgm-finetune: recurrent PPO fine-tuning (paper Section 3.6, Appendix A: 10M frames), from a
# tsgm-train checkpoint (bc_checkpoint=...; its model config is used) or from scratch (the
# model groups below, e.g. experiment=rgbd_rl). docs/rl.md.
# preset=smoke (tiny, from scratch, two updates), preset=cpu (2-core scale), preset=gpu.
# DD-PPO: torchrun --nproc_per_node=N .venv/bin/tsgm-finetune hydra.run.dir=<one dir> ...
defaults:
  - finetune_schema
  - model/encoder: small
  - model/mixer: cross
  - model/attention: decoder
  - model/policy: gru
  - logger: csv
  - _self_
  - experiment: tsgm
  - preset: none
  - preset/finetune@_global_: ${preset}

seed: 0
num_threads: null
device: auto               # the learner: auto (cuda when available) | cpu | cuda
bc_checkpoint: null         # a tsgm-train .ckpt; null: from scratch
ckpt_path: null             # resume: a tsgm-finetune .pt, or its checkpoints/ directory
fit_frames: 64              # from scratch: panoramas the descriptor is fitted on
max_minutes: null           # time cap (stops after the update that crosses it, checkpointed)
log_every_n_updates: 1
progress: true
debug_nan_at_update: null
debug_kill_at_update: null  # test hook: SIGKILL worker debug_kill_rank after that update
debug_kill_rank: 0
model:
  _target_: tsgm.models.agent.TSGMAgent
  dim: 128
  category_dim: 32
  memory:
    type: graph
    objects: true
env:
  split: train
  house_seeds: null
  episodes: null            # a fixed episode set instead (name or file), played in order
  episode_indices: null
  difficulty: [easy, medium, hard]
  episodes_per_house: 10
  max_steps: 500
  success_distance: 1.0     # the reference trains with 0.5 (and evaluates at 1.0)
  success_reward: 10.0
  slack_reward: -0.001      # per step (the reference's; -0.01 with reward=progress before)
  reward: paper             # paper: 0.2 max(progress, 0) + slack + 10 SPL on success | progress: d_{t-1} - d_t + slack + 10
  collision_reward: 0.0     # added on every blocked move (slides too); negative: a penalty (0: the paper's)
  detector: gt
  sliding: true             # blocked forward steps slide along walls (false: stay put)
  max_stuck_steps: null     # truncate an episode after N blocked steps in a row
  vector: async
ppo:                        # habitat-baselines PPO defaults (src/tsgm/rl/schema.py)
  num_envs: 4
  num_steps: 128
  total_frames: 10000000
  lr: 2.5e-4                # from scratch
  lr_from_bc: 3.0e-6        # from a bc_checkpoint (the paper's range); null: lr
  critic_lr: null           # the critic's own rate; null: lr
  critic_hidden_dim: 0      # the value head: 0 linear; N one tanh layer of N units
  critic_warmup_updates: 0  # PIRLNav: critic-only updates first (the actor held)
  actor_lr_warmup_updates: 0  # ... then the actor's rate ramps from 0 over this many
  anneal_lr: true
  gamma: 0.99
  gae_lambda: 0.95
  num_minibatches: 2
  update_epochs: 4
  clip_coef: 0.2
  ent_coef: 0.01
  vf_coef: 0.5
  aux_coef: 1.0
  max_grad_norm: 0.5
  # DD-PPO (torchrun --nproc_per_node=N): num_envs and num_steps are per worker; once
  # preempt_fraction of the workers finished their rollout, the rest stop theirs (after at
  # least preempt_min_steps of num_steps); 1.0: no preemption
  preempt_fraction: 0.6
  preempt_min_steps: 0.25
checkpoint:
  every_n_updates: 10
  keep: 2
  dirname: checkpoints

hydra:
  run:
    dir: outputs/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}
  job:
    name: finetune
