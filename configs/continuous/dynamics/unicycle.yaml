# The paper's unicycle UAV, state (x, y, v, φ), controls (a, ω) (DESIGN §3).
_target_: torch_lsoc.continuous.Unicycle
