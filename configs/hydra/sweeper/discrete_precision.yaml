# Optuna search of the discrete experiment's kernel: the column precision (row precision 1) that
# minimises the kernel composite's optimality gap on the new task, summed over subsystems (the
# task's objective, subsystems.*.gap). Needs the search extra: pip install -e ".[train,search]".
#   python train/discrete.py -m hydra/sweeper=discrete_precision
#   python train/summarize.py multirun/discrete/uav_grid/DATE_TIME
defaults:
  - optuna
direction: minimize
n_trials: 12
n_jobs: 1
# A trial that fails (its one line is in its folder's failed.txt) is recorded as failed; the search goes on.
max_failure_rate: 1.0
study_name: discrete_precision
sampler:
  seed: 0
params:
  kernel: row_column
  kernel.precision.1: tag(log, interval(0.25, 64))
