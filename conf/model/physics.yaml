# Physics baseline: drag + gravity + bounce, initial state from a Bayesian polynomial fit.
# Not trained by gradients: `tvae-train model=physics` estimates drag, bounce factors and table
# height from the training flights by least squares (fit_parameters: true), scores the
# validation and test flights and writes the checkpoint.
_target_: tvae.models.ForecastModule
_convert_: all
kind: physics
config:                   # tvae.physics.forecaster.PhysicsConfig
  fit_parameters: true
  drag: 0.15              # used as given when fit_parameters is false
  bounce: [0.9, 0.9, 0.9]
  table_z: 0.0
  max_bounces: 1
  n_fit: 30               # most recent given observations used for the fit
  degree: 2
  prior_var: 100.0
  noise_std: 0.01         # m
  integration_stride: 0   # grid steps per RK4 step, Hermite in between (1 = step by step;
                          # 0 = those nearest 0.08 s: ~2e-5 m from step by step)
  window: recent          # fit the most recent given observations (physics_paper: the first)
  state_at: middle        # draw the state at the fit window's middle (physics_paper: its start)
optimizer: null
scheduler: null
val_given: ${n_given}
