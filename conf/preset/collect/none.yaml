# @package _global_
# no preset: conf/collect.yaml as it is (the paper's scale)
