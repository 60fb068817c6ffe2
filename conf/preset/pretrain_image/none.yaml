# @package _global_
# no preset: conf/pretrain_image.yaml as it is (the 2-core CPU scale)
