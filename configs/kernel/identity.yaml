# Kernel weights w̄_f = exp(-½ (x^d - x^{d,f})ᵀ P (x^d - x^{d,f})) on stacked targets with the
# paper's P = I. A scalar precision never moves the weights off (½, ½) here: the new target is
# equidistant from both components (docs/discrete_experiment.md). kernel.precision=[row,col] gives one value per
# cell coordinate, repeated for every member.
_target_: torch_lsoc.models.TargetKernel
precision: 1.0
