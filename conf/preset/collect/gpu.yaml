# @package _global_
# the paper's scale (preset=gpu; Appendix A): 72 training houses x 200 episodes = 14,400
# episodes, 4,800 per difficulty, ~0.5 M steps, ~3.2 GB. Same data as the defaults; 16 workers
# for the 16-core GPU machines (rendering goes through the GPU's EGL there).
name: paper
num_houses: null
episodes_per_house: 200
episodes_per_shard: 50
difficulty_mix: [easy, medium, hard]
workers: 16
