# @package _global_
# no preset: conf/finetune.yaml as it is
