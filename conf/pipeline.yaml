# tsgm-pipeline: collect -> pretrain encoders -> BC (TSGM and baselines) -> short PPO ->
# evaluate every agent and the bounds -> report (src/tsgm/pipeline.py, docs/pipeline.md).
# make demo = tsgm-pipeline preset=demo (~20 min, 2 cores); make reproduce = preset=reproduce.
# Rerunning with the same hydra.run.dir resumes (finished steps are skipped).
defaults:
  - pipeline_schema
  - _self_
  - preset: none
  - preset/pipeline@_global_: ${preset}

stage_preset: demo          # preset=<this> for collect, pretraining, BC and PPO
encoders: pretrained        # pretrained | descriptors (training-free, no pretraining steps) |
                            # checkpoint (encoders_checkpoint's frozen encoders and tau: no pretraining)
backbone: shared            # shared: the image encoder trains on the object stage's frozen trunk (one pass per panorama) | separate
thresholds: measured        # measured: tau_i / tau_o from the pretraining runs | paper: 0.75 / 0.8
agents: [tsgm, vgm, rgbd_rl]
finetune: [tsgm]
checkpoint: last            # last | best: the training steps' checkpoint PPO and evaluation use
il_rounds: 0                # DAgger rounds after BC: roll out, label with the oracle, retrain
il_beta: 0.5                # round r executes the oracle's action with probability il_beta^r
il_max_steps: 200           # episode cap of the DAgger collections
eval_episodes: test_mini
eval_per_difficulty: 3      # a balanced subset; null: the whole set
eval_num_envs: 2
eval_device: cpu            # the evaluated agents': cpu | auto (CUDA when visible) | cuda
eval_deterministic: false   # sampled actions (habitat-baselines' evaluation); true: argmax
eval_figures: 2             # trajectory figures per learned agent (into the report)
released: []                # released agents played beside the trained ones (eval_released_<name>):
                            # names in data/checkpoints/manifest.json, e.g. [tsgm,tsgm_ppo], or paths
bounds: true                # oracle, random and blind (the previous-action 3-gram fit on this run's collection) too
seed: 0
launcher: local             # local | submitit_local | submitit_slurm: each step one job, submitted when the one before finished
launcher_params: null       # a mapping of submitit's: timeout_min, slurm_partition, gpus_per_node, cpus_per_task, mem_gb, ...
# extra overrides per step kind (collect, pretrain_object, pretrain_image, train, finetune,
# evaluate, report), each [] in the schema; on a shell: 'extra.train=["trainer.max_steps=50"]'

hydra:
  run:
    dir: outputs/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}
  job:
    name: pipeline
