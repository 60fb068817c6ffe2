# @package _global_
# the 2-core CPU set (debug=cpu): 24 training houses x 25 episodes = 600 episodes (200 per
# difficulty), 22k steps, 130 MB; 2-5 min with 2 workers on 2 cores (docs/data.md).
name: small
num_houses: 24
episodes_per_house: 25
episodes_per_shard: 25
workers: 2
