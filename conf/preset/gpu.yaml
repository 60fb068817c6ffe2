# @package _global_
# the paper-scale GPU preset: selects conf/preset/<stage>/gpu.yaml
