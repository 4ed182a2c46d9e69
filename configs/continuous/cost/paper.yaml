# The paper's running costs: q_j = 0.9 (‖p_j − g‖ − d_j^max) + 1.5 (‖p_j − p_k‖ − d_jk^max) for
# each pair (j, k) in `pairs`. The code fills in the members, the goal g (tasks.goal, shared by
# every task so Theorem 2 applies) and the offsets d^max (initial distances).
goal:
  _target_: torch_lsoc.continuous.GoalDistanceCost
  _partial_: true
  weights: 0.9
pair:
  _target_: torch_lsoc.continuous.PairDistanceCost
  _partial_: true
  weights: 1.5
pairs: [[1, 2]]
