# tsgm-evaluate: an agent on a fixed episode set -> results.csv, results.md (the paper's
# Table 1 / Table 2 layout), episodes.jsonl (resumable), metrics.json. docs/evaluation.md.
defaults:
  - evaluate_schema
  - _self_
  - preset: none
  - preset/evaluate@_global_: ${preset}

agent: oracle              # oracle | random | blind (previous-action 3-gram, sampled) | checkpoint
blind_data: data/trajectories/small  # agent=blind: the collection its n-gram is fit on (tsgm-collect preset=cpu)
ckpt_path: null            # agent=checkpoint: a tsgm-train checkpoint (.ckpt)
episodes: test_mini        # a committed set (test, test_mini, val, val_mini) or a file
max_episodes: null         # the first n episodes of the set
max_steps: 500             # an episode is truncated after this many actions (the paper: 500)
sliding: true              # blocked forward steps slide along walls, as habitat (false: stay put)
max_stuck_steps: null      # end an episode after N blocked steps in a row (habitat's 50); off
deterministic: true        # checkpoint agent: argmax actions (false: sample)
stop_threshold: null       # checkpoint agent: STOP iff p(STOP) >= this, else a move (sampled or argmax); null: STOP like any action
goal_sensor_threshold: null  # checkpoint agent: STOP also where the goal sensor's estimate >= this (alone: the only STOP); null: off
goal_similarity_threshold: null  # checkpoint agent (model.goal_similarity=true): STOP also where cos(frozen observation, frozen goal) >= this; null: off
goal_similarity_gate: null  # checkpoint agent (model.goal_similarity=true): never STOP where that cosine is below this (a veto on every STOP, the policy's own draw included); null: off
tuned_stop: true           # stop_threshold null: use the rule the training's selection tuned and stored in the checkpoint (selection.stop_thresholds), if any
graph_rules: {}            # checkpoint agent: graph rules over the ones it was trained with, e.g. +graph_rules.co_threshold=0.5 (tsgm.memory.graph.GraphConfig's fields; the weights are unchanged)
detector: gt               # gt | noisy (the paper tests with a real detector)
device: cpu                # checkpoint agent: where it runs (cpu | cuda)
seed: 0                    # episode i is reset with seed + i; the random agent's seed
num_envs: 1                # >1: episodes spread over this many envs, the agent batched over them
vector: async              # num_envs > 1: async (one process per env, spawn) | sync (in-process)
num_threads: 1             # the agent's torch threads (null: torch's default, one per core). With the default two evaluations side by side on 2 cores each played ~1.8 episodes a minute; with 1, 24-30 (spinning threads oversubscribe the cores)
figures: 0                 # draw the first n evaluated episodes into <run dir>/figures/
video: false               # figures: also a GIF per drawn episode
video_every: 0             # GIF: one frame every k steps (0: about 60 frames in all)
localization: false        # true: the appendix's localisation experiment instead (oracle only)
graph:                     # localization=true: frozen encoders and graph builder
  encoder: descriptor      # descriptor (training-free) | checkpoint
  image_checkpoint: null   # encoder=checkpoint: tsgm-pretrain-image's encoder.pt
  object_checkpoint: null  # encoder=checkpoint: tsgm-pretrain-object's encoder.pt
  fit_poses: 120           # descriptor: training-house panoramas its mean spectrum is fitted on
  # + the graph rules (tsgm.memory.graph.GraphConfig's defaults: N, M, tau_i, tau_o, ...)
  return_trip: false       # the oracle also walks back to the start (revisits: loop closures)
  revisit_radius: 0.5      # revisit steps (tsgm.eval.localization.REVISIT_*): back within r m
  revisit_min_age: 20      #   of a place stood on >= k steps before (scored apart, chance beside)
progress: true

hydra:
  run:
    dir: outputs/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}
  job:
    name: evaluate
