# A Lightning Trainer on the CPU (hydra.utils.instantiate(cfg.trainer, logger=..., callbacks=...)).
# Generic: any stage root sets max_steps / max_epochs / max_time on top of this group.
_target_: lightning.pytorch.Trainer
accelerator: cpu
devices: 1
precision: 32-true
max_epochs: -1            # -1: unlimited (bounded by max_steps / max_time)
max_steps: -1
max_time: null            # "DD:HH:MM:SS", a safety cap
log_every_n_steps: 10
gradient_clip_val: null
accumulate_grad_batches: 1
deterministic: false
benchmark: false
enable_checkpointing: true
enable_progress_bar: true
enable_model_summary: false
num_sanity_val_steps: 0
default_root_dir: ${hydra:runtime.output_dir}
