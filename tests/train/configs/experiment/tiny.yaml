# @package _global_
# A 3×3 grid for the tests of train/discrete.py's failure modes: the chain of 3 agents, 729 joint
# states in the 3-agent subsystem, so a whole run takes well under a second of solving.
name: tiny
world:
  rows: 3
  cols: 3
  obstacles: [[2, 2]]
starts: {1: [3, 1], 2: [3, 2], 3: [1, 3]}
tasks:
  goals: {1: [[1, 1], [1, 2]], 2: [[1, 1], [1, 2]], 3: [[3, 3], [2, 3]]}
  components:
    - {1: [1, 1], 2: [1, 1], 3: [3, 3]}
    - {1: [1, 2], 2: [1, 2], 3: [2, 3]}
  new: {1: [1, 2], 2: [1, 1], 3: [3, 3]}
  kappa: 100.0
episodes: 10
heatmap_agent: 2
