# @package _global_
# one batch of training, validation and test: checks the wiring, logs nothing
trainer:
  fast_dev_run: true
  enable_progress_bar: false
logger: null
test: true
