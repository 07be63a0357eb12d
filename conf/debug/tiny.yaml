# @package _global_
# small data, two epochs: a whole run in seconds for any model (tests, smoke checks)
data:
  n_train: 40
  n_test: 8
  batch_size: 16
  windows_per_epoch: 64
trainer:
  max_epochs: 2
  enable_progress_bar: false
plot_flights: 2
