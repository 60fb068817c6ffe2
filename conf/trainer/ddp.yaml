# Lightning DDP over all GPUs of the node (num_nodes > 1 under SLURM / torchrun).
# Batch sizes in the stage configs are per process.
defaults:
  - gpu
  - _self_

devices: -1
num_nodes: 1
strategy: ddp
sync_batchnorm: true
