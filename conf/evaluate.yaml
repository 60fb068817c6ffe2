# tsgm-evaluate: an agent on a fixed episode set -> results.csv, results.md (the paper's
# Table 1 / Table 2 layout), episodes.jsonl (resumable), metrics.json.
defaults:
  - evaluate_schema
  - _self_
  - debug: none
  - preset/evaluate@_global_: ${debug}

agent: oracle              # oracle | random | checkpoint
ckpt_path: null            # agent=checkpoint: a tsgm-train checkpoint (.ckpt)
episodes: test_mini        # a committed set (test, test_mini, val, val_mini) or a file
max_episodes: null         # the first n episodes of the set
deterministic: true        # checkpoint agent: argmax actions (false: sample)
detector: gt               # gt | noisy (the paper tests with a real detector)
seed: 0
progress: true

hydra:
  run:
    dir: outputs/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}
  job:
    name: evaluate
