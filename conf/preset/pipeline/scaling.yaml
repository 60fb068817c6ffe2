# @package _global_
# The scaling curve (issue 16): TSGM-IL success on the 300-episode val set against the BC
# budget, 15 / 30 / 60 / 120 minutes, each a fresh run from scratch on the cpu-preset data and
# encoders with its cosine schedule fitted to the cap (optim.fit_to_time), last.ckpt played
# with sampled actions; the oracle, random and blind bounds on the same episodes. About 6 h on 2
# cores (BC 3 h 45 min, four val evaluations). The report draws success against the budget
# (report/figures/scaling.png, from <root>/scaling.json). Rerunning the same hydra.run.dir
# resumes. Data size at a second point: the same with 'extra.collect=["episodes_per_house=52"]'
# (4x the episodes) into another root, or a fraction of this collection's houses with
# 'extra.train=["data.train_fraction=0.5"]' (no second collection). The new recipe beside it:
# checkpoint=best and extra.train with selection.episodes=val_mini (docs/imitation.md).
stage_preset: cpu
agents: [tsgm]
finetune: []
budgets: [15, 30, 60, 120]
eval_episodes: val
eval_per_difficulty: null
checkpoint: last
extra:
  pretrain_object: ["trainer.max_time=00:00:12:00"]
  pretrain_image: ["trainer.max_time=00:00:12:00"]
  train: ["trainer.max_steps=1000000"]   # the budget's time cap ends every run
