# @package _global_
# Paper Example 2 (train/continuous.py's default): generalise to the new target (35, 20).
# train/continuous.py adds configs/continuous/ to the search path, so `experiment=new_target` works there.
defaults:
  - override /continuous/tasks@tasks: new_target
name: new_target
