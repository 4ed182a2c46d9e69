# train/discrete.py: the discrete LSOC experiment (docs/discrete_experiment.md). Each group builds one library
# object from a `_target_` node; an experiment picks the groups and sets the rest. Keys, types and
# defaults of everything else (lam, seed, episodes, ...) are the structured config
# `DiscreteConfig` in train/discrete.py: a misspelt key or a wrong type fails at composition.
# See every value with: python train/discrete.py --cfg job
defaults:
  - discrete_schema
  - _self_
  - world: paper_5x5
  - graph: chain3
  - cost: paper
  - tasks: paper
  - kernel: identity
  - solver: auto
  - experiment: uav_grid

# Run and sweep folders are unique per run (microseconds and the process id), and a run refuses a
# folder that holds another run's results (train/common/rundir.py; the callback checks before
# Hydra writes .hydra/ into it).
hydra:
  run:
    dir: outputs/discrete/${name}/${now:%Y-%m-%d_%H-%M-%S.%f}_${pid:}
  sweep:
    dir: multirun/discrete/${name}/${now:%Y-%m-%d_%H-%M-%S.%f}_${pid:}
    subdir: ${hydra.job.num}
  callbacks:
    run_directories:
      _target_: common.callbacks.RunDirectories
      entry: discrete
