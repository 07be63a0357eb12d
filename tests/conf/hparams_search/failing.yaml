# @package _global_
# Test sweep: four trials, some of which crash in their first epoch (callbacks.boom.epoch=0).
defaults:
  - override /hydra/sweeper: tvae_optuna
  - override /hydra/sweeper/sampler: random

task_name: sweep_failing
callbacks:
  boom:
    _target_: tests.helpers.FailAtEpoch
    epoch: 99
hydra:
  mode: MULTIRUN
  sweeper:
    study_name: failing
    n_trials: 4
    sampler:
      seed: 9            # draws 99, 0, 99, 0
    params:
      callbacks.boom.epoch: choice(0, 99)
