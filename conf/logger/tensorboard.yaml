# TensorBoard through Lightning: <run dir>/tensorboard. Needs `pip install tensorboard`
# (not a tsgm dependency).
_target_: lightning.pytorch.loggers.TensorBoardLogger
save_dir: ${hydra:runtime.output_dir}
name: tensorboard
version: ""
default_hp_metric: false
