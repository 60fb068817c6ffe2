# @package _global_
# the 2-core CPU scale (about 30 min a stage): selects conf/preset/<stage>/cpu.yaml
