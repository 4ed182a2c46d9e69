# Paper Example 2: two components with targets (35, 28) and (35, 14) for every agent; the new
# task's target (35, 20). The running cost's goal is the new target for every task (Theorem 2
# needs one running cost). Final cost h^f = Σ_members (d/2)(‖p − p^f‖ − c) + α.
starts: [[10.0, 10.0, 0.3, 0.0], [10.0, 30.0, 0.3, 0.0], [10.0, 20.0, 0.3, 0.0]]
goal: [35.0, 20.0]
components: [[35.0, 28.0], [35.0, 14.0]]
new: [35.0, 20.0]
final_cost:
  _target_: torch_lsoc.continuous.DistanceFinalCost
  _partial_: true
  scale: 80.0
  offset: 0.0
  bonus: 0.0
