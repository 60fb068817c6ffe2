# Weights & Biases through Lightning. Never prompts: the mode is WANDB_MODE when set, else
# "offline" (the run is written under <run dir>/wandb; `wandb sync` uploads it later). To log
# online: `wandb login` once, then WANDB_MODE=online (or logger.mode=online).
_target_: lightning.pytorch.loggers.WandbLogger
project: tsgm
name: ${hydra:job.name}
group: null               # e.g. the sweep name, to group a multirun's runs
tags: []
save_dir: ${hydra:runtime.output_dir}
mode: ${oc.env:WANDB_MODE,offline}
log_model: false
