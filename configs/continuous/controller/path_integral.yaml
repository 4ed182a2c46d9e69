# One receding-horizon path-integral controller per subsystem (K rollouts, horizon steps of dt,
# temperature λ, model noise σ per control channel: R = λ(σσᵀ)⁻¹). The window ends at the
# episode's final time (the paper's finite horizon). Sized to run on 2 CPU cores in minutes.
_target_: torch_lsoc.continuous.subsystem_controllers
_partial_: true
n_rollouts: 64
horizon: 15
dt: 0.2
lam: 5.0
noise_sigma: [1.0, 0.5]
# false: every step samples around zero (no plan carried over), see RecedingHorizonController.
warm_start: true
