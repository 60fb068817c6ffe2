# @package _global_
# make reproduce: selects conf/preset/pipeline/reproduce.yaml (its stages run at their cpu
# presets, ~2 h)
