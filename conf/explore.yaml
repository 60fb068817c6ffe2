# tsgm-explore: render a built-in house, run the oracle on a few episodes, draw the map,
# the panorama strips and write metrics.json into the run directory.
defaults:
  - explore_schema
  - _self_
  - preset: none
  - preset/explore@_global_: ${preset}

house_seed: 3000          # first test house; any int builds that house
aliasing: none            # none | rooms | high: look-alike rooms (adds look_alike_rooms.png)
difficulty: hard          # easy | medium | hard
num_episodes: 3
seed: 0
env:
  detector: gt
  max_steps: 500

hydra:
  run:
    dir: outputs/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}
  job:
    name: explore
