# train/desirability.py: learned desirabilities of the paper's continuous examples. The problem
# (graph, dynamics, costs, tasks, controller noise and λ) is configs/continuous.yaml's, so that
# train/continuous.py learned_from=RUN_DIR uses the networks on the problem they were trained for.
# The learned group is configs/continuous/learned/; keys and types: DesirabilityConfig in
# train/desirability.py. See it all: --cfg job
defaults:
  - desirability_schema
  - _self_
  - graph: chain3
  - continuous/dynamics@dynamics: unicycle
  - continuous/cost@cost: paper
  - continuous/controller@controller: path_integral
  - continuous/kernel@kernels: identity_and_balanced
  - continuous/tasks@tasks: new_target
  - continuous/learned@learned: paper
  - experiment: new_target

hydra:
  run:
    dir: outputs/desirability/${name}/${now:%Y-%m-%d_%H-%M-%S.%f}_${pid:}
  sweep:
    dir: multirun/desirability/${name}/${now:%Y-%m-%d_%H-%M-%S.%f}_${pid:}
    subdir: ${hydra.job.num}
  callbacks:
    run_directories:
      _target_: common.callbacks.RunDirectories
      entry: desirability
