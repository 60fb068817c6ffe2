# @package _global_
# no scale preset (the default): each stage root's own defaults
