# @package _global_
# make reproduce: the largest scale that fits in about two hours on 2 cores. Every stage at its
# cpu preset (936 episodes of the 72 houses; the shared width-16 encoder backbone; d = 64
# agents), with time caps cut to fit: encoders 12 min each, BC 15 min per agent (four agents:
# tsgm, vgm, rgbd_rl, smt) after its one-off feature caching (~1.5 min per encoder set with the
# shared backbone, 438 frames/s; it was ~10 min with the separate ResNet18s), PPO 10 min for
# TSGM; the whole test_mini set (30 episodes) per agent. Measured with the separate encoders
# (docs/pipeline.md): 2 h 17 min end to end, 1 h 53 min of it training.
stage_preset: cpu
agents: [tsgm, vgm, rgbd_rl, smt]
eval_per_difficulty: null
extra:
  pretrain_object: ["trainer.max_time=00:00:12:00"]
  pretrain_image: ["trainer.max_time=00:00:12:00"]
  train: ["trainer.max_time=00:00:15:00"]
  finetune: [max_minutes=10]
