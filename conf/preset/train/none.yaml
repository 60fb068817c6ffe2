# @package _global_
# no preset: conf/train.yaml as it is
