# Paper Example 1: three components with the same target (30, 20) and different (c, d, α) of the
# final cost h^f = Σ_members (d_f/2)(‖p − p^f‖ − c_f) + α_f; the new task is their composite.
starts: [[5.0, 5.0, 0.3, 0.0], [5.0, 35.0, 0.3, 0.0], [5.0, 20.0, 0.3, 0.0]]
goal: [30.0, 20.0]
components: [[30.0, 20.0], [30.0, 20.0], [30.0, 20.0]]
new: [30.0, 20.0]
final_cost:
  _target_: torch_lsoc.continuous.DistanceFinalCost
  _partial_: true
  scale: [80.0, 60.0, 100.0]
  offset: [0.0, 1.0, 2.0]
  bonus: [0.0, 5.0, 10.0]
