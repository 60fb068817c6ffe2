# tsgm-report: the result tables and figures of a set of runs on one Markdown page
# (report.md + figures/ in the run directory). runs=[dir,...] and/or root=<dir of runs>.
defaults:
  - report_schema
  - _self_
  - preset: none
  - preset/report@_global_: ${preset}

runs: []
root: null
title: tsgm report

hydra:
  run:
    dir: outputs/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}
  job:
    name: report
