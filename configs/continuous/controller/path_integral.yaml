# One receding-horizon path-integral controller per subsystem (K rollouts, horizon steps of dt,
# temperature λ, model noise σ per control channel: R = λ(σσᵀ)⁻¹). The window ends at the
# episode's final time (the paper's finite horizon): horizon 100 = duration / dt, so every
# window runs to t_f. The model noise is the paper's own noise level (σ, ν) = (0.05, 0.025), the
# plant's disturbance; λ = 0.0125 gives R = diag(5, 20). Sized to run on 2 CPU cores in minutes.
_target_: torch_lsoc.continuous.subsystem_controllers
_partial_: true
n_rollouts: 64
horizon: 100
dt: 0.2
lam: 0.0125
noise_sigma: [0.05, 0.025]
# false: every step samples around zero (no plan carried over), see RecedingHorizonController.
warm_start: true
