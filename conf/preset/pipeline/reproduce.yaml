# @package _global_
# make reproduce: the largest scale that fits in about two and a half hours on 2 cores. Every
# stage at its cpu preset (936 episodes of the 72 houses; the shared width-16 encoder backbone;
# d = 64 agents), with time caps cut to fit: encoders 12 min each, BC 20 min per agent (four
# agents: tsgm, vgm, rgbd_rl, smt) after its one-off feature caching (~1.5 min per encoder set
# with the shared backbone, 438 frames/s), PPO 10 min for TSGM; the whole test_mini set (30
# episodes) per agent. BC keeps the checkpoint that navigates best: val_mini (30 episodes of
# the validation houses, sampled actions) is played every 400 steps and after the last, the
# cosine schedule ends inside the cap (optim.fit_to_time), and PPO and evaluation take that
# best.ckpt (checkpoint: best; docs/training.md, "Selecting the checkpoint by navigation").
# Earlier figure (docs/pipeline.md), with the separate encoders and 15-min BC, last.ckpt:
# 2 h 17 min end to end, 1 h 53 min of it training.
stage_preset: cpu
agents: [tsgm, vgm, rgbd_rl, smt]
eval_per_difficulty: null
checkpoint: best
extra:
  pretrain_object: ["trainer.max_time=00:00:12:00"]
  pretrain_image: ["trainer.max_time=00:00:12:00"]
  train: ["trainer.max_time=00:00:20:00", "selection.episodes=val_mini",
          "selection.every_n_steps=400"]
  finetune: [max_minutes=10]
