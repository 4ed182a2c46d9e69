# Learned values V_θ^f(x̄, t) of every subsystem of the paper's examples (train/desirability.py).
# network: one trunk with F heads per subsystem; the value splits into a part of the positions
#   (unactuated) and a part of every coordinate scaled by actuated_scale (speed and heading set
#   the control −R⁻¹Bᵀ∇V, which is small next to V: see torch_lsoc.continuous.learned.ValueNetwork);
#   quadratic_degree: a learned quadratic form in the inputs beside the MLPs, its coefficients
#   polynomials of this degree in time (null: none; exact for linear-quadratic values).
# training: torch_lsoc.continuous.learned.TrainingConfig (path loss, Adam, cosine schedule), then
#   relative_entropy_steps of the closed loop's own cost from the episode's start (perturbed by
#   starts.start_noise), each on relative_entropy_paths new paths.
# starts: where training paths start: the episode's start states (perturbed by start_noise) with
#   probability from_start; states uniform in the region box at times uniform in
#   [0, region_latest·t_f] with probability from_region; else states of `reference_episodes`
#   path-integral runs of every component task (at random steps, perturbed by reference_noise per
#   member coordinate). The reference runs are also what the learned V is validated against.
# team: rounds of further training on each subsystem's joint states along the team's own closed
#   loop, where every agent follows its own subsystem's network (torch_lsoc.studies.TeamRounds): per
#   round, `episodes` team runs of every component task (of `targets` targets drawn from the
#   conditioned box for the conditioned networks), then `steps` path-loss steps from the states of
#   every round's runs so far (perturbed by `noise`; a `share` of the starts, the rest as `starts`)
#   and `relative_entropy_steps` closed-loop steps from them (perturbed by `closed_loop_noise`), at lr;
#   none by default (rounds: 0): on the paper's examples the last stage below does what they did not.
# region: the box (per member: x, y, v, φ) the inputs are normalised over.
network:
  width: 64
  depth: 2
  activation: silu
  actuated_scale: 0.01
  final_blend: null
  quadratic_degree: null
training:
  _target_: torch_lsoc.continuous.learned.TrainingConfig
  steps: 200
  paths: 128
  reuse: 4
  dt: 0.4
  substeps: 1
  loss: path
  quadrature: left
  ito_correction: false
  lr: 1.0e-3
  lr_final: 1.0e-5
  clip: 1.0
  exploration: [0.3, 0.1]
  exploration_time: 2.0
  control_limit: [3.0, 1.5]
  own_paths: true
  restarts: 0.3
  restart_noise: [1.0, 1.0, 0.2, 0.2]
  renormalise_every: 0
  relative_entropy_steps: 50
  relative_entropy_paths: 128
  relative_entropy_lr: 1.0e-3
  relative_entropy_dt: null  # the second phase on the training dt
  relative_entropy_chunk: null  # all its paths at once (a number bounds its memory: docs/learned_experiment.md)
  checkpoint_every: 100
  seed: 0
starts:
  reference_episodes: 4
  reference_noise: [1.0, 1.0, 0.2, 0.2]
  from_start: 0.5
  start_noise: [1.0, 1.0, 0.1, 0.1]
  from_region: 0.5
  region_latest: 0.9
team:
  rounds: 0
  episodes: 32
  targets: 8
  steps: 100
  relative_entropy_steps: 50
  lr: 3.0e-4
  share: 1.0
  noise: [1.0, 1.0, 0.2, 0.2]
  closed_loop_noise: [0.5, 0.5, 0.1, 0.1]
# team_closed_loop: the last stage, every subsystem's network together on the team's own closed
#   loop (torch_lsoc.studies.TeamClosedLoop): `steps` Adam steps (lr -> lr_final, cosine) of `paths`
#   team paths from the episode's start (perturbed by starts.start_noise), every agent on its own
#   subsystem's network, minimising the sum of the subsystems' costs plus each network's path loss;
#   steps: 0 skips it.
team_closed_loop:
  steps: 150
  paths: 128
  lr: 3.0e-4
  lr_final: 3.0e-6
region:
  low: [5.0, 5.0, 0.0, -1.0]
  high: [40.0, 35.0, 3.0, 1.7]
# A target-conditioned value per subsystem (every member's target an input), trained over a box of
# targets; `learned_conditioned` in train/continuous.py uses it at the new target with no training.
conditioned:
  enabled: true
  low: [30.0, 10.0]
  high: [40.0, 32.0]
