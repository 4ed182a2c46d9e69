# Newton-Krylov (GMRES) after a short fixed-point warm-up.
# Keyword arguments of torch_lsoc.discrete.solve; tol null: 1e-12 in float64, 1e-5 in float32.
_target_: torch_lsoc.discrete.solve
_partial_: true
method: krylov
tol: null
max_iter: 100000
