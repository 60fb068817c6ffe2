# @package _global_
# two tiny (easy) episodes in one training house, one per shard, in-process: a few seconds
name: smoke
houses: [1000]
episodes_per_house: 2
episodes_per_shard: 1
difficulty_mix: [easy]
workers: 1
