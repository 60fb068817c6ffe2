# @package _global_
# profile (Lightning's SimpleProfiler): per-hook timings printed at the end of the run and
# written to <run dir>/fit-profile.txt. Combine with a scale: tsgm-train preset=cpu debug=profile
trainer:
  profiler:
    _target_: lightning.pytorch.profilers.SimpleProfiler
    dirpath: ${hydra:runtime.output_dir}
    filename: profile
