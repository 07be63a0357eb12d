# @package _global_
# The paper's simulated setup (Sec. V-A): 2000 training (10 % of them validation) and 200 test
# flights of the paper's simulator, T = 1.2 s at 180 Hz. Run every model with
#   tvae-train -m experiment=paper_sim model=tvae,tvae_ci,lstm,physics
# then compare the newest run of each: tvae-compare experiment_tag=paper_sim
defaults:
  - override /data: sim

task_name: paper_sim
tags:
  experiment: paper_sim
data:
  n_train: 2000
  n_test: 200
  seed: 0
