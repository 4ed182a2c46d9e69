# The paper's 5×5 grid (docs/discrete_experiment.md): cells [row, col], 1-based. The passive "wind" moves uniformly
# to the cell itself or one of its 4-neighbours inside the grid (GridWorld.wind).
_target_: torch_lsoc.models.GridWorld
rows: 5
cols: 5
obstacles: [[3, 2], [4, 3], [2, 4]]
