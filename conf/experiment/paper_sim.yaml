# @package _global_
# The paper's simulated setup (Sec. V-A): 2000 training (10 % of them validation) and 200 test
# flights of the paper's simulator, T = 1.2 s at 180 Hz. Run every model with
#   make paper-sim     (trains tvae, tvae_ci, physics, lstm; then tvae-compare)
defaults:
  - override /data: sim

task_name: paper_sim
tags:
  experiment: paper_sim
trainer:
  max_time: null            # no wall-time cap: the full 400 epochs
data:
  n_train: 2000
  n_test: 200
  seed: 0
