# The paper's unicycle UAV, state (x, y, v, φ), controls (a, ω) (docs/continuous_experiment.md).
_target_: torch_lsoc.models.Unicycle
