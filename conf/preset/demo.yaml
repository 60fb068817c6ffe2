# @package _global_
# the main job's scale (make demo, about 20 min for the whole pipeline on 2 cores):
# selects conf/preset/<stage>/demo.yaml
