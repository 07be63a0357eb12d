# @package _global_
# The shipped MPI ball-gun recordings (158 flights, table at z ~ 0.79 m): 20 % test flights,
# 10 % of the rest validation; rotation/translation augmentation as the original code did.
#   make real-mpi      (trains tvae, tvae_ci, lstm, physics and an augmented tvae; compares)
defaults:
  - override /data: real

task_name: real_mpi
tags:
  experiment: real_mpi
trainer:
  max_time: null
data:
  rotation_deg: 45.0
  translation: [0.6, 0.8, 0.0]
anchor:
  enabled: true   # TVAE: its mean blended with the ball model's, weights fitted on validation (tvae.anchor)
calibration:
  enabled: true   # TVAE: latent temperature fitted on the validation flights (tvae.calibration)
