# @package _global_
# the demo pipeline's set (make demo): all 72 training houses x 2 episodes = 144 episodes (48
# per difficulty), ~5.3k steps, about 35 s with 2 workers
name: demo
num_houses: null
episodes_per_house: 2
episodes_per_shard: 2
workers: 2
