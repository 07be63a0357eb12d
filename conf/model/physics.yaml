# @package _global_
# Physics baseline: drag + gravity + bounce, initial state from a Bayesian polynomial fit.
# "Training" estimates drag, bounce factors and table height from the training flights
# (fit_parameters: true), scores one validation pass and writes the checkpoint.
model:
  _target_: tvae.models.physics_module.PhysicsModule
  _convert_: all
  fit_parameters: true
  drag: 0.15            # used as given when fit_parameters is false
  bounce: [0.9, 0.9, 0.9]
  table_z: 0.0
  max_bounces: 1
  n_fit: 30             # first n given observations used for the fit
  degree: 2
  prior_var: 100.0
  noise_std: 0.01       # m
  integration_stride: 8 # RK4 steps of 8 grid steps, Hermite in between (1 = step by step)
trainer:
  max_epochs: 1
  limit_train_batches: 1
  gradient_clip_val: null
