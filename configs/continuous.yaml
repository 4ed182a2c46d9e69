# train/continuous.py: the paper's continuous examples (docs/continuous_experiment.md). Each group builds library
# objects from `_target_` nodes; an experiment (configs/experiment/{new_target,final_cost}.yaml)
# picks the tasks and sets the rest. Keys, types and defaults of everything else are the
# structured config `ContinuousConfig` in train/continuous.py. See it all: --cfg job
defaults:
  - continuous_schema
  - _self_
  - graph: chain3
  - continuous/dynamics@dynamics: unicycle
  - continuous/cost@cost: paper
  - continuous/controller@controller: path_integral
  - continuous/kernel@kernels: identity_and_balanced
  - continuous/tasks@tasks: new_target
  - experiment: new_target

# Run and sweep folders are unique per run (microseconds and the process id), and a run refuses a
# folder that holds another run's results (train/common/rundir.py; the callback checks before
# Hydra writes .hydra/ into it).
hydra:
  run:
    dir: outputs/continuous/${name}/${now:%Y-%m-%d_%H-%M-%S.%f}_${pid:}
  sweep:
    dir: multirun/continuous/${name}/${now:%Y-%m-%d_%H-%M-%S.%f}_${pid:}
    subdir: ${hydra.job.num}
  callbacks:
    run_directories:
      _target_: common.callbacks.RunDirectories
      entry: continuous
