# @package _global_
# a GPU node: the agent acts on CUDA (when visible) for 16 env processes; the sampled actions'
# generator lives on that device, so sampled runs differ from a CPU run of the same seed
device: auto
num_envs: 16
progress: false
