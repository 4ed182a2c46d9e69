# Kernel log-weights on stacked targets, each run in every composite mode. `identity`: the paper's
# P = I (in Example 2 subsystem 2 gets w ≈ (e^-42, 1): the composite is component 2).
# `balanced`: P = 0.005 I, which puts every subsystem's weights near (0.45, 0.55), close to the
# (3/7, 4/7) that interpolates the targets' y = 28 and 14 to the new 20 (docs/continuous_experiment.md).
identity:
  _target_: torch_lsoc.kernel_log_weights
  _partial_: true
  precision: 1.0
balanced:
  _target_: torch_lsoc.kernel_log_weights
  _partial_: true
  precision: 0.005
