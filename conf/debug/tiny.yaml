# @package _global_
# small data and networks: a whole run in seconds (tests, smoke checks)
data:
  n_train: 40
  n_test: 8
  batch_size: 16
  windows_per_epoch: 64
model:
  latent_dim: 8
  encoder_hidden: [32]
  decoder_hidden: [32]
  decoder_out_hidden: [32]
trainer:
  max_epochs: 2
  enable_progress_bar: false
plot_flights: 2
