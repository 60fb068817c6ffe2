# tsgm-collect: oracle (shortest-path follower) episodes in the training houses, stored as
# HDF5 shards + manifest.json for behaviour cloning (docs/data.md). Defaults = the paper's
# scale (Appendix A): 200 episodes x 72 training houses = 14,400 episodes, difficulties in
# equal thirds (preset=gpu: the same with 16 workers). Smaller: preset=smoke (2 tiny episodes),
# preset=cpu (72 houses x 13 episodes, the 2-core CPU set). Who drives: rollout.policy=oracle |
# dart | dagger (docs/data.md); stop examples and multi-goal episodes: stop_examples,
# goals_per_episode.
# Multirun over shard ranges: tsgm-collect -m num_jobs=4 job_index=0,1,2,3
defaults:
  - collect_schema
  - _self_
  - preset: none
  - preset/collect@_global_: ${preset}

name: paper
out_dir: data/trajectories/${name}   # relative to the working directory; git-ignored
split: train
houses: null              # explicit list of house seeds; null: the split's houses
num_houses: null          # the first N houses of the split; null: all (72 for train)
episodes_per_house: 200
episodes_per_shard: 50    # one shard (HDF5 file) per (house, chunk of episodes)
difficulty_mix: [easy, medium, hard]   # cycled over episode index, rotated by house
seed: 0
stop_examples: 0          # K STOP-labelled steps added at each goal's end (turns in place,
                          # forward steps that stay within the oracle's stop radius)
goals_per_episode: 1      # goals chained in one episode (the memory kept), as the reference's 5
rollout:                  # who drives; the expert (oracle or explorer) labels every visited state
  policy: oracle          # oracle | dart (noise injection) | dagger (a checkpoint drives)
  noise: 0.25             # dart: chance a step executes a random other move
  checkpoint: null        # dagger: the tsgm-train / tsgm-finetune checkpoint rolled out
  beta: 0.0               # dagger: chance a step executes the oracle's action instead
  deterministic: false    # dagger: the agent's argmax instead of a sample
  round: 0                # recorded in the manifest
  expert: oracle          # who labels: oracle (shortest path, the paper's) | explorer (searches
                          # frontiers until the goal is in sight, then the oracle; tsgm.sim.explorer)
  view_radius: 3.0        # explorer: metres a pose sees (line of sight) for its seen map
  goal_view_radius: 3.0   # explorer: the goal is in sight within this many metres (line of sight)
workers: 2                # spawned processes, each with its own env; <= 1: in-process
num_jobs: 1
job_index: 0
verify: sha256            # how a rerun checks completed shards: size | sha256
progress: true
env:
  detector: gt            # gt boxes carry instance ids (object-encoder labels)
  max_steps: 500
  max_detections: 32
  min_detection_pixels: 12
  oracle_stop_radius: 0.5
  sliding: true           # blocked forward steps slide along walls (false: stay put)
storage:
  compression: gzip       # gzip | lzf | null (docs/data.md has the measurements)
  compression_level: 1
  chunk_steps: 8          # frames per chunk of rgb/depth
  depth_dtype: float16    # float16 (<= 0.05 % relative error) | float32

hydra:
  run:
    dir: outputs/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}
  job:
    name: collect
