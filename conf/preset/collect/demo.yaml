# @package _global_
# the demo pipeline's set (make demo): 8 training houses x 12 episodes = 96 episodes (32 per
# difficulty), ~3.5k steps, about a minute with 2 workers
name: demo
num_houses: 8
episodes_per_house: 12
episodes_per_shard: 12
workers: 2
