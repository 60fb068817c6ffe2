# @package _global_
# the scaling curve of issue 16: selects conf/preset/pipeline/scaling.yaml (TSGM-IL at
# 15/30/60/120 min of BC, ~6 h)
