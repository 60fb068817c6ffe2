# @package _global_
# no debug mode (the default)
