# Entry point config of `tvae-train`: one group per concern, composed below.
defaults:
  - data: sim
  - trainer: default
  - model: tvae
  - callbacks: default
  - logger: mlflow
  - paths: default
  - scoring: default
  - anchor: default
  - calibration: default
  - hydra: default
  - _self_
  - experiment: null
  - hparams_search: null
  - debug: null

task_name: train
# readable MLflow run name; null = "<model>-<data>-<date>-<time>"
run_name: null
tags: {}
seed: 42
# resume training from a checkpoint (e.g. .../checkpoints/last.ckpt); see README
ckpt_path: null
# the value `main` returns (what sweeps optimise): best value of the checkpoint monitor
optimized_metric: ${oc.select:callbacks.model_checkpoint.monitor,val/loss}
# in Optuna sweeps: failed trials allowed, as a fraction of hydra.sweeper.n_trials
sweep_max_failure_rate: 0.5
# evaluate the best checkpoint on the test set and log prediction plots after training
test: true
# number of test flights drawn in the logged prediction figure
plot_flights: 3
