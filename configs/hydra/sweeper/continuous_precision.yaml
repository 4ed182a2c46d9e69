# Optuna search of the continuous experiment's balanced kernel: the precision that maximises the
# success of Example 2's offline composite with those kernel weights (under the disturbance its
# recordings were made under: 85 % at P = 0.005, 95 % on another random stream, see docs/results.md). Needs the
# search extra. objective=KEY on the command line optimises another number of results.json.
#   python train/continuous.py -m hydra/sweeper=continuous_precision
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
  objective: modes.offline_composite_balanced_kernel_weights_recorded_disturbance.success_rate
  # Above about 0.03 the weights are all but one-hot (P = 1 gives (e^-42, 1)), and the composite is a component.
  kernels.balanced.precision: tag(log, interval(0.0005, 0.05))
