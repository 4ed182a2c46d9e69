# @package _global_
# Paper Example 1: the components differ only in their final cost; the new task is their composite.
defaults:
  - override /continuous/tasks@tasks: final_cost
name: final_cost
