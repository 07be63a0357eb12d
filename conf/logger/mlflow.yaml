mlflow:
  _target_: lightning.pytorch.loggers.MLFlowLogger
  experiment_name: ${task_name}
  run_name: ${run_name}
  # local sqlite store by default (paths.mlflow_uri); any MLflow tracking URI works:
  #   tvae-train paths.mlflow_uri=http://mlflow-host:5000
  tracking_uri: ${paths.mlflow_uri}
  # a new experiment's files: beside a sqlite store, where a tracking server keeps them
  artifact_location: ${tvae_artifacts:${.tracking_uri},${paths.root_dir}}
  run_id: null           # continue an existing run when resuming
  log_model: false       # tvae-train logs the best and last checkpoints itself
