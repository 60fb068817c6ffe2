# Lightning CSV logger: <run dir>/csv/metrics.csv and hparams.yaml. The default logger.
_target_: lightning.pytorch.loggers.CSVLogger
save_dir: ${hydra:runtime.output_dir}
name: csv
version: ""
