# @package _global_
# no preset: conf/report.yaml as it is
