# @package _global_
# Paper Example 2 (train/continuous.py's default): generalise to the new target (35, 20).
defaults:
  - override /continuous/tasks@tasks: new_target
name: new_target
