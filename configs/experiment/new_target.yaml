# @package _global_
# Paper Example 2 (train/continuous.py's default): generalise to the new target (35, 20).
# Used by train/continuous.py only (train/discrete.py refuses it: its schema has no such keys).
defaults:
  - override /continuous/tasks@tasks: new_target
name: new_target
