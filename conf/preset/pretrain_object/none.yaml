# @package _global_
# no preset: conf/pretrain_object.yaml as it is (the 2-core CPU scale)
