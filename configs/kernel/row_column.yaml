# Per-coordinate precision (row, col), repeated for every member: a column offset from a
# component's targets costs 4x a row offset, so the weights move off (1/2, 1/2) towards the
# component whose targets differ from the new ones by rows (docs/discrete_experiment.md).
_target_: torch_lsoc.models.TargetKernel
precision: [1.0, 4.0]
