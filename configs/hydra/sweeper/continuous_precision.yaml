# Optuna search of the continuous experiment's balanced kernel: the precision that maximises the
# balanced online composite's success rate (the task's objective,
# modes.online_composite_balanced.success_rate). Needs the search extra.
#   python train/continuous.py -m hydra/sweeper=continuous_precision experiment=new_target
#   python train/summarize.py multirun/continuous/new_target/DATE_TIME
defaults:
  - optuna
direction: maximize
n_trials: 8
n_jobs: 1
# A trial that fails (its one line is in its folder's failed.txt) is recorded as failed; the search goes on.
max_failure_rate: 1.0
study_name: continuous_precision
sampler:
  seed: 0
params:
  kernels.balanced.precision: tag(log, interval(0.0005, 1.0))
