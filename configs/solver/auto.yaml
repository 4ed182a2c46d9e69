# Fixed point, switching to Newton-Krylov when the measured contraction predicts a slow fixed point.
# Keyword arguments of torch_lsoc.discrete.solve; tol null: 1e-12 in float64, 1e-5 in float32.
_target_: torch_lsoc.discrete.solve
_partial_: true
method: auto
tol: null
max_iter: 100000
