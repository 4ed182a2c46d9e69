# The paper's running costs, one list of terms per central agent (1-based); q_j is their sum:
#   q_1 = 3.5 (|r2-r1| + |c2-c1|) + o(x1) o(x2),  q_2 = 3.5 (|r2-r1| + |c2-c1|) + o(x1) o(x2) o(x3),
#   q_3 = 3.5 o(x2) o(x3),  with o = 50 on an obstacle and 2.5 elsewhere.
1:
  - {_target_: torch_lsoc.models.GridPairDistanceCost, weight: 3.5, agents: [1, 2]}
  - {_target_: torch_lsoc.models.GridObstacleCost, weight: 1.0, obstacle: 50.0, free: 2.5}
2:
  - {_target_: torch_lsoc.models.GridPairDistanceCost, weight: 3.5, agents: [1, 2]}
  - {_target_: torch_lsoc.models.GridObstacleCost, weight: 1.0, obstacle: 50.0, free: 2.5}
3:
  - {_target_: torch_lsoc.models.GridObstacleCost, weight: 3.5, obstacle: 50.0, free: 2.5}
