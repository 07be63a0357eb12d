mlflow:
  _target_: lightning.pytorch.loggers.MLFlowLogger
  experiment_name: ${task_name}
  run_name: ${run_name}
  # local sqlite store by default; any MLflow tracking URI works (http://host:5000 ...)
  tracking_uri: ${oc.env:MLFLOW_TRACKING_URI,sqlite:///${paths.root_dir}/mlruns/mlflow.db}
  artifact_location: ${paths.root_dir}/mlruns/artifacts
  run_id: null           # continue an existing run when resuming
  log_model: false       # tvae-train logs the best and last checkpoints itself
