# @package _global_
# tiny, fast, CPU (tests, CI): selects conf/preset/<stage>/smoke.yaml of the stage being run
