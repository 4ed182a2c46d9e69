# @package _global_
# The paper's discrete experiment: 3 UAVs on the 5×5 grid (docs/discrete_experiment.md), the default of
# train/discrete.py. Override any part, e.g. `kernel.precision=[1,4]` or `tasks.kappa=3`.
defaults:
  - override /world: paper_5x5
  - override /graph: chain3
  - override /cost: paper
  - override /tasks: paper
  - override /kernel: identity

name: uav_grid
starts: {1: [5, 1], 2: [5, 2], 3: [1, 5]}
lam: 1.0
