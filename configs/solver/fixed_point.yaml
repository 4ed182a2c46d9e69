# Log-space fixed point (soft value iteration) only.
# Keyword arguments of torch_lsoc.discrete.solve; tol null: 1e-12 in float64, 1e-5 in float32.
_target_: torch_lsoc.discrete.solve
_partial_: true
method: fixed_point
tol: null
max_iter: 100000
