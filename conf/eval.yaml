# `tvae-eval ckpt=<checkpoint path>` or `tvae-eval run_id=<MLflow run id>`: the paper's
# metrics on a test set.
defaults:
  - data: sim
  - paths: default
  - scoring: default
  - hydra: default
  - _self_

task_name: eval
ckpt: null                  # checkpoint path ...
run_id: null                # ... or MLflow run id (its best checkpoint)
tracking_uri: ${paths.mlflow_uri}
given: null                 # for the error-vs-given curve; null = 5, 10, 15, ... < horizon
seed: 0
latency_calls: 200
bootstrap:                  # intervals of every headline number: whole test flights resampled
  level: 0.9
  resamples: 2000          # at least 100
output_dir: ${paths.output_dir}
log_to_mlflow: true         # metrics and files into the model's run (or a new "eval" run)
