# @package _global_
# no preset: conf/pipeline.yaml as it is
