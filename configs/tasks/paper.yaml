# Goal cells per agent (a subsystem's boundary: every member on one of its goal cells), the
# component tasks' targets, the new task's targets ({agent: [row, col]}), and the final-cost
# weight: h = kappa Σ_members |x_a - x_a^d|_1. kappa must exceed a step's running cost (>= 6.25
# here) or stopping early on a wrong goal cell is optimal.
goals:
  1: [[2, 2], [3, 3], [2, 3]]
  2: [[2, 2], [3, 3], [2, 3]]
  3: [[4, 5], [5, 4], [5, 5]]
components:
  - {1: [2, 2], 2: [2, 2], 3: [4, 5]}
  - {1: [3, 3], 2: [3, 3], 3: [5, 4]}
new: {1: [2, 3], 2: [2, 3], 3: [5, 5]}
kappa: 100.0
