# @package _global_
# Pre-training for the MPI recordings (step 1 of `make sim2real`): TVAE on domain-randomised
# simulated flights shaped like the recordings — their grid (100 Hz, T = 1.2 s), launch
# positions and velocities (fitted to all 158 recordings' first 8 observations, test flights
# included; spreads widened),
# the table height the physics fit finds on the real training flights (`make sim2real` passes
# it), spin, drag, bounce, noise and dropped frames drawn per flight (data=sim_random) — and
# the augmentation of experiment=real_mpi. experiment=sim2real then fine-tunes it.
defaults:
  - override /data: sim_random

task_name: sim2real_pretrain
tags:
  experiment: sim2real
  variant: tvae_pretrained
trainer:
  max_time: null
  max_epochs: 200
data:
  n_train: 4000
  n_test: 200
  horizon: 1.2
  rate_hz: 100.0
  rotation_deg: 45.0
  translation: [0.6, 0.8, 0.0]
  simulator:
    rate_hz: [95.0, 105.0]          # the recordings' rate is ~100 Hz
    pos_mean: [0.36, 2.95, 1.35]    # m; recordings: std (0.14, 0.01, 0.03)
    pos_std: [0.2, 0.05, 0.05]
    vel_mean: [0.31, -3.99, 2.35]   # m/s; recordings: std (0.14, 0.59, 0.31)
    vel_std: [0.25, 0.9, 0.5]
    reverse_fraction: 0.0           # every recorded flight goes towards -y
    physics:
      drag: [0.07, 0.17]            # the physics fit to the recordings: 0.098
      table_z: [0.78, 0.80]         # make sim2real: the physics fit's height ± 1 cm
